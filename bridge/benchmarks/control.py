"""The closed loop, measured with real processes on loopback.

- :func:`serve_round_trip`: one 200-agent frame to ``risknet serve`` in another
  process and its pairs back, again and again from one client (p50/p99 of the
  round trip one query at a time; frames/s with a few queries in flight, and one
  by one).
- :func:`lockstep_ratio`: ``risknet run`` on the ~380-vehicle highway with a trivial
  lock-step controller (another process that answers every step with no command)
  over the same run free-running; alternating, medians of steps/s.
- :func:`realtime_lag`: ``risknet run --realtime 1`` on the default highway; the
  largest lag behind the wall clock and the achieved factor from its status
  messages.

``python -m bridge.benchmarks.control controller ENDPOINT KEY`` is the trivial
controller's process.
"""

from __future__ import annotations

import contextlib
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time as wallclock
from pathlib import Path

import numpy as np


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _risknet(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def highway_frame(agents: int = 200, seed: int = 0) -> dict:
    """A highway-like frame: ``agents`` cars on 3 lanes each way over 1 km."""
    rng = np.random.default_rng(seed)
    lane = rng.integers(0, 6, agents)
    eastbound = lane < 3
    speed = rng.uniform(22.0, 36.0, agents)
    heading = np.where(eastbound, 0.0, np.pi)
    return {
        "agent_id": np.array([f"v{k}" for k in range(agents)]),
        "kind": np.where(rng.random(agents) < 0.15, "truck", "car"),
        "x": np.sort(rng.uniform(0.0, 1000.0, agents)),
        "y": np.where(eastbound, -3.5 * lane - 2.0, 3.5 * (lane - 3) + 2.0),
        "vx": speed * np.cos(heading),
        "vy": np.zeros(agents),
        "heading": heading,
        "length": np.full(agents, 4.5),
        "width": np.full(agents, 1.8),
    }


def serve_round_trip(
    agents: int = 200, queries: int = 300, warmup: int = 20, in_flight: int = 4
) -> dict:
    """Latency (one query at a time) and throughput (``in_flight`` queries at a time).

    A client that waits for each reply before it sends the next query gets 1/latency
    frames/s (``serve_frames_per_s_one_by_one``); a service's throughput is what it
    answers while queries queue up, as they do with several clients or one client
    that keeps a few queries in flight (``serve_frames_per_s``: ``in_flight``
    threads of one client session, ``queries`` in all).
    """
    from risknet.client import ScoreClient

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    service = _risknet("serve", "--listen", endpoint)
    try:
        if "answering" not in service.stdout.readline():
            raise RuntimeError(f"risknet serve did not start: {service.stderr.read()}")
        frame = highway_frame(agents)
        times = []
        with ScoreClient(endpoint) as client:
            for _ in range(warmup):  # compiles the kernels in the service, opens routes
                pairs = client.score(frame).num_rows
            t_all = wallclock.perf_counter()
            for _ in range(queries):
                t0 = wallclock.perf_counter()
                client.score(frame)
                times.append(wallclock.perf_counter() - t0)
            one_by_one = queries / (wallclock.perf_counter() - t_all)
            pipelined = _pipelined_rate(client, frame, queries, in_flight)
    finally:
        service.terminate()
        service.wait(timeout=30)
    ms = np.asarray(times) * 1e3
    return {
        "serve_agents": agents,
        "serve_pairs_per_frame": pairs,
        "serve_p50_ms": round(float(np.percentile(ms, 50)), 3),
        "serve_p99_ms": round(float(np.percentile(ms, 99)), 3),
        "serve_frames_per_s": round(pipelined, 1),
        "serve_in_flight": in_flight,
        "serve_frames_per_s_one_by_one": round(one_by_one, 1),
    }


def _pipelined_rate(client, frame, queries: int, in_flight: int) -> float:
    """frames/s answered with ``in_flight`` queries outstanding (each thread sends its
    next query when its reply is in); every reply is checked to be a pairs table."""
    start = threading.Barrier(in_flight + 1)
    rows: list[int] = []
    errors: list[BaseException] = []

    def worker(n: int) -> None:
        start.wait()
        try:
            for _ in range(n):
                rows.append(client.score(frame).num_rows)
        except BaseException as exc:  # reported below, not lost in a thread
            errors.append(exc)

    shares = [queries // in_flight + (k < queries % in_flight) for k in range(in_flight)]
    threads = [threading.Thread(target=worker, args=(n,)) for n in shares]
    for thread in threads:
        thread.start()
    start.wait()
    t0 = wallclock.perf_counter()
    for thread in threads:
        thread.join()
    elapsed = wallclock.perf_counter() - t0
    if errors:
        raise RuntimeError(f"pipelined queries failed: {errors[0]}")
    if len(rows) != queries or len(set(rows)) != 1:
        raise RuntimeError(f"pipelined queries: {len(rows)} replies of {queries}, rows {set(rows)}")
    return queries / elapsed


def _run_rate(out: Path, args: list[str]) -> float:
    """steps/s of one ``risknet run`` (its own wall time, from runs.parquet)."""
    import pyarrow.parquet as pq

    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "run", "highway", "--out", str(out), *args],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"risknet run {args}: {proc.stderr.strip()}")
    row = pq.read_table(out / "runs.parquet").to_pylist()[-1]
    return row["steps"] / row["wall_time_s"]


def lockstep_ratio(duration: float = 40.0, repeats: int = 3) -> dict:
    from bridge.benchmarks.sumo import HIGHWAY_400, param_args

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    controller = subprocess.Popen(
        [sys.executable, "-m", "bridge.benchmarks.control", "controller", endpoint, "bench/ctl"],
        stdout=subprocess.PIPE,
        text=True,
    )
    common = [*param_args(HIGHWAY_400), "--duration", f"{duration:g}", "--no-progress"]
    rates: dict[str, list[float]] = {"free": [], "lockstep": []}
    try:
        controller.stdout.readline()  # ready
        with tempfile.TemporaryDirectory(prefix="risknet-bench-lockstep-") as tmp:
            for k in range(repeats):
                free_args = [*common, "--listen", f"tcp/127.0.0.1:{_free_port()}"]
                rates["free"].append(_run_rate(Path(tmp) / f"free{k}", free_args))
                locked = [*common, "--connect", endpoint, "--controller", "bench/ctl"]
                rates["lockstep"].append(_run_rate(Path(tmp) / f"lock{k}", locked))
    finally:
        controller.terminate()
        controller.wait(timeout=30)
    free, locked = statistics.median(rates["free"]), statistics.median(rates["lockstep"])
    return {
        "lockstep_free_steps_per_s": round(free, 1),
        "lockstep_steps_per_s": round(locked, 1),
        "lockstep_ratio": round(locked / free, 3),
        "lockstep_ratio_per_repeat": [
            round(b / a, 3) for a, b in zip(rates["free"], rates["lockstep"], strict=True)
        ],
    }


def realtime_lag(duration: float = 60.0) -> dict:
    """The largest lag of ``--realtime 1`` over a run of ``duration`` simulated s."""
    import zenoh

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    finals: list[dict] = []
    done = threading.Event()

    def on_status(sample) -> None:
        status = json.loads(sample.payload.to_bytes())
        if status.get("final"):
            finals.append(status)
            done.set()

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(cfg) as session, tempfile.TemporaryDirectory() as tmp:
        session.declare_subscriber("risknet/*/status", on_status)
        args = ["run", "highway", "--duration", f"{duration:g}", "--realtime", "1"]
        args += ["--connect", endpoint, "--out", tmp, "--no-progress"]
        run = _risknet(*args)
        _, err = run.communicate(timeout=duration * 3 + 120)
        if run.returncode != 0:
            raise RuntimeError(f"risknet run --realtime: {err.strip()}")
        done.wait(10)
    if not finals or "realtime" not in finals[0]:
        raise RuntimeError("no final status with the pacer's figures")
    paced = finals[0]["realtime"]
    return {
        "realtime_sim_s": duration,
        "realtime_max_lag_ms": round(1e3 * paced["max_lag_s"], 2),
        "realtime_achieved_factor": paced["achieved"],
    }


def _controller_main(endpoint: str, key: str) -> int:
    """A trivial lock-step controller: every query gets an empty command list."""
    import signal

    import zenoh

    from bridge.sim.interrupts import raise_interrupt

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    # raising, not setting an Event a wait could hold the lock of (bridge.cli.serve)
    signal.signal(signal.SIGTERM, raise_interrupt)

    def answer(query) -> None:  # nothing to decode: answering on Zenoh's thread is fine
        with query:
            query.reply(key, b"[]")

    with zenoh.open(cfg) as session:
        session.declare_queryable(key, answer)
        print("ready", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            while True:  # wakes to run the handler: SIGTERM may go to a Zenoh thread
                wallclock.sleep(0.5)
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["controller"]:
        sys.exit(_controller_main(sys.argv[2], sys.argv[3]))
    sys.exit(f"usage: python -m {__spec__.name} controller ENDPOINT KEY")
