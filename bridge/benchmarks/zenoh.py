"""Live publishing over Zenoh, measured with real processes on loopback.

- :func:`latency`: a 10k-pair step from :class:`bridge.live.sink.ZenohSink` to a
  subscriber in another process that decodes it (median and p99).
- :func:`throughput`: 10k-pair steps/s through the sink to a decoding
  subscriber, and small messages/s on one key.
- :func:`slow_subscriber`: ``risknet run`` throughput with a subscriber that
  sleeps in its Zenoh handler, divided by the throughput with none (and with
  ``--no-zenoh`` for reference).

Each returns a JSON-ready dict. ``python tools/zenoh_bench.py [--quick]``
runs all three and prints them. Everything stays on 127.0.0.1 with
multicast scouting off.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time as wallclock
from pathlib import Path
from types import SimpleNamespace

import numpy as np

SUBSCRIBER_MODES = ("decode", "count", "sleep")
# stop after this many messages (0: no limit), after this many seconds without
# one (0: never), and sleep this long in the handler (the slow subscriber)
SUBSCRIBER_OPTIONS = {"count": 0, "idle": 0.0, "sleep": 0.0}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _percentiles(values, qs=(50, 99), scale: float = 1.0) -> dict:
    if not values:
        return {f"p{q}": None for q in qs}
    arr = np.asarray(values, dtype=np.float64) * scale
    return {f"p{q}": round(float(np.percentile(arr, q)), 3) for q in qs}


def synthetic_step(pairs: int = 10_000, seed: int = 0, step: int = 1):
    """A real scored step with exactly ``pairs`` ordered pairs (all registered measures)."""
    from risknet.engine import score_frame
    from risknet.frame import AgentKind, Frame, PairIndex

    n = math.ceil((1 + math.sqrt(1 + 4 * pairs)) / 2)  # n (n - 1) >= pairs
    rng = np.random.default_rng(seed)
    kinds = rng.choice([int(AgentKind.CAR), int(AgentKind.TRUCK), int(AgentKind.BUS)], n)
    frame = Frame.from_kinematics(
        step=step,
        time=step * 0.1,
        agent_id=[f"veh.{k}" for k in range(n)],
        kind=kinds,
        x=rng.uniform(0, 200, n),
        y=rng.uniform(0, 12, n),
        heading=rng.normal(0, 0.05, n),
        speed=rng.uniform(15, 35, n),
        length=np.where(kinds == int(AgentKind.CAR), 4.5, 12.0),
        width=np.where(kinds == int(AgentKind.CAR), 1.8, 2.5),
        lane=[f"e_{k % 3}" for k in range(n)],
        speed_limit=np.full(n, 33.3),
    )
    i, j = np.nonzero(~np.eye(n, dtype=bool))
    index = PairIndex(i[:pairs].astype(np.int32), j[:pairs].astype(np.int32))
    return score_frame(frame, pairs=index)


def _at_step(scores, step: int):
    """The same scored step renumbered (cheap: arrays are shared)."""
    from risknet.frame import PairScores

    frame = dataclasses.replace(scores.frame, step=step, time=round(step * 0.1, 6))
    return PairScores(frame=frame, pairs=scores.pairs, measures=scores.measures)


class SubscriberProcess:
    """A subscriber in another process (``python -m bridge.benchmarks.zenoh _subscriber``)."""

    def __init__(self, mode: str, keyexpr: str, *, connect=None, listen=None, **options) -> None:
        unknown = set(options) - set(SUBSCRIBER_OPTIONS)
        if mode not in SUBSCRIBER_MODES or unknown:
            raise ValueError(f"subscriber mode {mode!r} / options {sorted(unknown)}")
        spec = {**SUBSCRIBER_OPTIONS, **options, "mode": mode, "key": keyexpr}
        spec.update(connect=connect, listen=listen)
        command = [sys.executable, "-m", "bridge.benchmarks.zenoh", json.dumps(spec)]
        self.proc = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        line = self.proc.stdout.readline()
        if line.strip() != "READY":
            self.proc.kill()
            raise RuntimeError(f"benchmark subscriber failed: {line}{self.proc.stderr.read()}")

    def result(self, timeout: float = 60.0, stop: bool = False) -> dict:
        if stop and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            raise RuntimeError(f"benchmark subscriber gave no result: {err[-2000:]}") from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = wallclock.monotonic() + timeout
    while not predicate():
        if wallclock.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        wallclock.sleep(0.01)


@contextlib.contextmanager
def _publisher(run_id: str):
    """A sink on a private loopback port, and that port's endpoint."""
    from bridge.live.bus import LiveBus
    from bridge.live.sink import ZenohSink

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with LiveBus.open(listen=[endpoint]) as bus:
        # No CPU budget: these figures are what the sink can do, not what a run allows.
        sink = ZenohSink(bus.session, run_id, scenario="synthetic", alerts=[], budget=None)
        try:
            yield bus, sink, endpoint
        finally:
            sink.close("completed")


def latency(
    pairs: int = 10_000, messages: int = 200, rate_hz: float = 20.0, warmup: int = 10
) -> dict:
    """Publish-to-decode latency of a ``pairs``-pair step, paced at ``rate_hz``.

    ``handoff_to_decoded_ms``: from the call of ``ZenohSink.write``
    (encoding on the publisher thread included) to the table decoded by a
    subscriber in another process. ``put_to_decoded_ms``: from the Zenoh put.
    """
    from bridge.sim.session import StepState

    base = synthetic_step(pairs)
    run_id = "bench-latency"
    with _publisher(run_id) as (_bus, sink, endpoint):
        sub = SubscriberProcess(
            "decode", f"risknet/{run_id}/pairs", connect=endpoint, count=warmup + messages, idle=2.0
        )
        try:
            _wait(lambda: sink.subscribed("pairs"), 15.0, "the subscriber to match")
            period = 1.0 / rate_hz
            next_t = wallclock.perf_counter()
            for k in range(1, warmup + messages + 1):
                scores = _at_step(base, k)
                sink.write(StepState(scores.frame, ()), scores)
                next_t += period
                delay = next_t - wallclock.perf_counter()
                if delay > 0:
                    wallclock.sleep(delay)
            result = sub.result(timeout=30.0)
        finally:
            sub.kill()
        stats = sink.stats()
    records = [r for r in result["records"] if r["step"] > warmup]
    size = result.get("bytes", [0])
    return {
        "pairs": pairs,
        "messages": messages,
        "rate_hz": rate_hz,
        "received": len(records),
        "payload_kib": round(statistics.median(size) / 1024, 1) if size else None,
        "handoff_to_decoded_ms": _percentiles(
            [r["decoded"] - r["t_step"] for r in records], scale=1e3
        ),
        "put_to_decoded_ms": _percentiles([r["decoded"] - r["t_pub"] for r in records], scale=1e3),
        "put_to_received_ms": _percentiles(
            [r["received"] - r["t_pub"] for r in records], scale=1e3
        ),
        "decode_ms": _percentiles([r["decode_ms"] for r in records]),
        "sink_write_cpu_us_per_step": round(stats["write_cpu_us_per_step"], 1),
        "sink_encode_cpu_us_per_step": round(stats["encode_cpu_us_per_step"], 1),
        "sink_put_cpu_us_per_step": round(stats["put_cpu_us_per_step"], 1),
        "sink_put_wall_us_per_step": round(stats["put_us_per_step"], 1),
    }


def throughput(pairs: int = 10_000, seconds: float = 3.0, small_seconds: float = 2.0) -> dict:
    """Steps/s of ``pairs``-pair tables through the sink, and small messages/s on one key."""
    import zenoh

    from bridge.sim.session import StepState

    base = synthetic_step(pairs)
    run_id = "bench-throughput"
    with _publisher(run_id) as (bus, sink, endpoint):
        sub = SubscriberProcess("decode", f"risknet/{run_id}/pairs", connect=endpoint, idle=2.0)
        try:
            _wait(lambda: sink.subscribed("pairs"), 15.0, "the subscriber to match")
            # As fast as the publisher thread takes them: at most one step waiting.
            started = wallclock.perf_counter()
            k = 0
            while wallclock.perf_counter() - started < seconds:
                if sink.queued_steps > 1:
                    wallclock.sleep(0.0002)
                    continue
                k += 1
                scores = _at_step(base, k)
                sink.write(StepState(scores.frame, ()), scores)
            written_s = wallclock.perf_counter() - started
            _wait(lambda: not sink.queued_steps, 10.0, "the hand-off queue to drain")
            big = sub.result(timeout=30.0)
        finally:
            sub.kill()
        stats = sink.stats()
        # Small messages: raw puts of a status-sized JSON on one key.
        small_key = f"risknet/{run_id}/small"
        counter = SubscriberProcess("count", small_key, connect=endpoint, idle=1.5)
        try:
            publisher = bus.session.declare_publisher(
                small_key, congestion_control=zenoh.CongestionControl.DROP
            )
            _wait(lambda: bool(publisher.matching_status.matching), 15.0, "the counter")
            payload = json.dumps({"step": 1, "time": 0.1, "agents": 250, "pairs": 10_000}).encode()
            sent = 0
            started = wallclock.perf_counter()
            while wallclock.perf_counter() - started < small_seconds:
                for _ in range(1000):
                    publisher.put(payload)
                sent += 1000
            small_s = wallclock.perf_counter() - started
            small = counter.result(timeout=30.0)
            publisher.undeclare()
        finally:
            counter.kill()
    decoded = big["count"]
    span = big["last"] - big["first"] if decoded > 1 else 0.0
    return {
        "pairs": pairs,
        "steps_written": k,
        "published_steps_per_s": round(stats["published"].get("pairs", 0) / written_s, 1),
        "published": stats["published"].get("pairs", 0),
        "dropped_at_handoff": stats["dropped_steps"],
        "decoded": decoded,
        "decoded_steps_per_s": round((decoded - 1) / span, 1) if span > 0 else None,
        "decoded_mib_per_s": round((decoded - 1) * big["mean_bytes"] / span / 2**20, 1)
        if span > 0
        else None,
        "small_payload_bytes": len(payload),
        "small_sent_per_s": round(sent / small_s),
        "small_received_fraction": round(small["count"] / sent, 3),
        "small_received_per_s": round((small["count"] - 1) / (small["last"] - small["first"]))
        if small["count"] > 1 and small["last"] > small["first"]
        else None,
    }


def _run_once(
    scenario: str,
    duration: float,
    out: Path,
    tag: str,
    zenoh_args: list[str],
    *,
    stats_dir: Path,
    extra: list[str],
) -> dict:
    import pyarrow.parquet as pq

    run_id = f"bench-{scenario}-{tag}"
    command = [sys.executable, "-m", "bridge.cli", "run", scenario, "--duration", str(duration)]
    command += ["--out", str(out), "--run-id", run_id, "--no-progress", *zenoh_args, *extra]
    # the command line's override of LiveOptions.stats_dir (bridge.cli.live_args.STATS_ENV)
    env = {**os.environ, "RISKNET_ZENOH_STATS": str(stats_dir)}
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log, env=env)
        # wait4: the run's own CPU time, steadier than wall time on a shared machine.
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            log.seek(0)
            raise RuntimeError(f"risknet run failed ({proc.returncode}): {log.read()[-2000:]}")
    cpu_s = usage.ru_utime + usage.ru_stime
    runs = pq.read_table(out / "runs.parquet").to_pylist()
    row = next(r for r in runs if r["run_id"] == run_id)
    stats_file = stats_dir / f"{run_id}.json"
    stats = json.loads(stats_file.read_text()) if stats_file.exists() else None
    return {
        "run_id": run_id,
        "steps": row["steps"],
        "wall_time_s": round(row["wall_time_s"], 3),
        "steps_per_s": round(row["steps"] / row["wall_time_s"], 2),
        "cpu_s": round(cpu_s, 3),
        "steps_per_cpu_s": round(row["steps"] / cpu_s, 2),
        "pairs_scored": row["pairs_scored"],
        "sink": stats,
    }


def slow_subscriber(
    scenario: str = "highway",
    duration: float = 60.0,
    repeats: int = 3,
    sleep_s: float = 0.1,
    extra_args: tuple[str, ...] = (),
) -> dict:
    """Run throughput with a subscriber that sleeps ``sleep_s`` in its handler / with none.

    Runs alternate (none, slow, slow, none, ...) in fresh processes so drift
    on a shared machine hits both alike; each figure is the median over
    ``repeats`` runs of steps / wall time (``runs.parquet``). The slow
    subscriber listens on a private loopback port and the run connects to
    it, so it is matched from the first step; its handler sleeps on Zenoh's
    own thread, the worst case (the network backs up to the run's DROP).
    """
    results: dict[str, list[dict]] = {"none": [], "slow": [], "no_zenoh": []}
    slow_seen: list[dict] = []
    order = []
    for r in range(repeats):
        order += ["none", "slow"] if r % 2 == 0 else ["slow", "none"]
    order.append("no_zenoh")
    with tempfile.TemporaryDirectory(prefix="risknet-bench-") as tmp:
        root = Path(tmp)
        for n, case in enumerate(order):
            tag = f"{case}-{n}"
            run = functools.partial(
                _run_once, scenario, duration, root / f"data-{n}", tag,
                stats_dir=root / "stats", extra=[*extra_args],
            )  # fmt: skip
            endpoint = f"tcp/127.0.0.1:{_free_port()}"
            if case == "no_zenoh":
                results[case].append(run(["--no-zenoh"]))
            elif case == "none":
                results[case].append(run(["--listen", endpoint]))
            else:
                key = f"risknet/bench-{scenario}-{tag}/**"
                sub = SubscriberProcess("sleep", key, listen=endpoint, sleep=sleep_s)
                try:
                    results[case].append(run(["--connect", endpoint]))
                    slow_seen.append(sub.result(timeout=30.0, stop=True))
                finally:
                    sub.kill()

    def med(case: str, figure: str) -> float:
        return statistics.median(r[figure] for r in results[case])

    none, slow, bare = (med(c, "steps_per_s") for c in ("none", "slow", "no_zenoh"))
    cpu_none, cpu_slow, cpu_bare = (med(c, "steps_per_cpu_s") for c in ("none", "slow", "no_zenoh"))
    return {
        "scenario": scenario,
        "duration_s": duration,
        "repeats": repeats,
        "handler_sleep_s": sleep_s,
        "steps_per_s_no_subscriber": none,
        "steps_per_s_slow_subscriber": slow,
        "steps_per_s_no_zenoh": bare,
        "ratio_slow_over_none": round(slow / none, 4),
        "ratio_none_over_no_zenoh": round(none / bare, 4),
        # The same from the run process's CPU time (user + system, all its
        # threads, Zenoh's included): what the run spends per step, less
        # sensitive to other load on the machine than wall time.
        "steps_per_cpu_s_no_subscriber": cpu_none,
        "steps_per_cpu_s_slow_subscriber": cpu_slow,
        "steps_per_cpu_s_no_zenoh": cpu_bare,
        "cpu_ratio_slow_over_none": round(cpu_slow / cpu_none, 4),
        "cpu_ratio_none_over_no_zenoh": round(cpu_none / cpu_bare, 4),
        "slow_subscriber_received": [s["count"] for s in slow_seen],
        "runs": results,
    }


# -- the subscriber process ------------------------------------------------------
def _subscriber_main(spec: str) -> int:
    """The subscriber process: ``spec`` is the JSON that SubscriberProcess passes."""
    args = SimpleNamespace(**json.loads(spec))

    import zenoh

    from bridge.live.bus import zenoh_config
    from bridge.live.subscriber import RiskSubscriber

    cfg = zenoh_config(
        connect=[args.connect] if args.connect else [],
        listen=[args.listen] if args.listen else [],
    )
    # a flag, not an Event: the handler runs in the main thread, which may hold an
    # Event's lock inside wait() (a deadlock); and the main thread wakes every 0.1 s to
    # run it, as the kernel may hand SIGTERM to one of Zenoh's threads
    stopping: list[bool] = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    result: dict = {"count": 0, "first": None, "last": None}
    with zenoh.open(cfg) as session:
        if args.mode == "decode":
            records, sizes = [], []
            sub = RiskSubscriber(args.key, session=session, max_pending=100_000, liveliness=False)
            print("READY", flush=True)
            while not stopping:
                msg = sub.recv(timeout=args.idle or 0.5)
                if msg is None:
                    if args.idle and result["count"]:
                        break
                    continue
                t0 = wallclock.perf_counter()
                table = msg.table()
                t1 = wallclock.perf_counter()
                decoded = wallclock.time()
                a = msg.attachment or {}
                records.append(
                    {
                        "step": a.get("step"),
                        "rows": table.num_rows,
                        "t_step": a.get("t_step"),
                        "t_pub": a.get("t_pub"),
                        "received": msg.received_at,
                        "decoded": decoded,
                        "decode_ms": 1e3 * (t1 - t0),
                    }
                )
                sizes.append(len(msg.payload))
                result["count"] += 1
                result["first"] = result["first"] or decoded
                result["last"] = decoded
                if args.count and result["count"] >= args.count:
                    break
            sub.close()
            result["dropped_here"] = sub.dropped
            result["mean_bytes"] = float(np.mean(sizes)) if sizes else 0.0
            result["bytes"] = sizes[:: max(1, len(sizes) // 50)]
            for r in records:
                for k in ("t_step", "t_pub"):
                    r[k] = r[k] if r[k] is not None else float("nan")
            result["records"] = records
        else:
            lock = threading.Lock()

            def handler(sample) -> None:
                now = wallclock.time()
                with lock:
                    result["count"] += 1
                    result["first"] = result["first"] or now
                    result["last"] = now
                if args.sleep:
                    wallclock.sleep(args.sleep)  # on Zenoh's thread: the worst case

            sub = session.declare_subscriber(args.key, handler)
            print("READY", flush=True)
            while not stopping:
                wallclock.sleep(0.1)
                if args.idle and result["last"] and wallclock.time() - result["last"] > args.idle:
                    break
                if args.count and result["count"] >= args.count:
                    break
            sub.undeclare()
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":  # the subscriber process of SubscriberProcess
    sys.exit(_subscriber_main(sys.argv[1]))
