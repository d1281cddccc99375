"""Live risk over Zenoh: real sessions and real processes on 127.0.0.1, multicast off."""

import dataclasses
import json
import socket
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from helpers import read_table, risknet

from bridge.benchmarks.zenoh import SubscriberProcess, latency, synthetic_step
from bridge.cli.live_args import STATS_ENV
from bridge.live.alerts import AlertRule, AlertTracker, default_alert_rules
from bridge.live.bus import LiveBus
from bridge.live.codec import agents_arrow, column_metadata, decode_ipc, encode_ipc, pairs_arrow
from bridge.live.options import PORT_ENV, ZenohConfigError
from bridge.live.sink import ZenohSink
from bridge.live.subscriber import RiskSubscriber, top_rows
from bridge.store.tables import (
    AGENTS_SCHEMA,
    agents_columns,
    build_table,
    pairs_columns,
    pairs_schema,
)
from risknet.frame import PairIndex, PairScores
from risknet.measures import COLUMNS


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def as_plain(table: pa.Table):
    """Dictionary columns as strings, floats with NaN kept comparable."""
    return table.to_pandas().astype(object).where(table.to_pandas().notna(), None)


# -- pure parts -------------------------------------------------------------------
def test_fast_arrow_tables_equal_the_parquet_tables():
    scores = synthetic_step(500)
    schema = pairs_schema(list(COLUMNS))
    fast = pairs_arrow(scores, schema)
    slow = build_table([pairs_columns(scores)], schema)
    assert fast.schema.equals(slow.schema)
    assert as_plain(fast).equals(as_plain(slow))
    fast = agents_arrow(scores, AGENTS_SCHEMA)
    slow = build_table([agents_columns(scores)], AGENTS_SCHEMA)
    assert fast.schema.equals(slow.schema)
    assert as_plain(fast).equals(as_plain(slow))
    payload = encode_ipc(fast, {"risknet.step": "1"})
    back = decode_ipc(payload)
    assert back.schema.metadata[b"risknet.step"] == b"1" and back.num_rows == fast.num_rows


def _scores(step, field_ab, with_b=True):
    """Agents a, (b), c; pairs (a,b), (b,a) carry ``field_ab``, (a,c) stays low."""
    from conftest import make_frame

    agents = [{"id": "a", "x": 0.0}, {"id": "c", "x": 30.0}]
    if with_b:
        agents.insert(1, {"id": "b", "x": 10.0})
    frame = make_frame(agents, step=step, time=step * 0.1)
    if with_b:
        i, j = np.array([0, 1, 0], dtype=np.int32), np.array([1, 0, 2], dtype=np.int32)
        field = np.array([field_ab, field_ab * 0.9, 1.0])
    else:
        i, j = np.array([0], dtype=np.int32), np.array([1], dtype=np.int32)
        field = np.array([1.0])
    measures = {"field": field, "distance": np.full(i.size, 10.0)}
    return PairScores(frame=frame, pairs=PairIndex(i, j), measures=measures)


def test_alerts_have_hysteresis_one_alert_per_conflict():
    rule = AlertRule.parse("field>20000:10000")
    tracker = AlertTracker([rule], run_id="r")
    events = []
    for step, value in enumerate([0, 25000, 15000, 30000, 21000, 12000, 5000, 25000], start=1):
        events += [(step, m["event"], m) for m in tracker.update(_scores(step, value))]
    kinds = [(s, e) for s, e, _ in events]
    # Raised at 25000, kept through 15000 (above the clear level), cleared at 5000,
    # raised again at 25000: both orders of the pair make one alert.
    assert kinds == [(2, "raised"), (7, "cleared"), (8, "raised")]
    raised, cleared = events[0][2], events[1][2]
    assert {raised["ego_id"], raised["other_id"]} == {"a", "b"}
    assert raised["value"] == 25000 and cleared["peak"] == 30000
    assert cleared["reason"] == "below" and cleared["since_step"] == 2
    assert cleared["duration_s"] == pytest.approx(0.5)
    # The pair leaves the scene: cleared as gone.
    gone = tracker.update(_scores(9, 0, with_b=False))
    assert [(m["event"], m["reason"]) for m in gone] == [("cleared", "gone")]
    json.dumps(events[0][2], allow_nan=False)


def test_an_alert_whose_value_comes_and_goes_undefined_is_one_alert():
    """At a collision TTC is 0, then NaN on steps where the two are no longer follower
    and leader: the alert stays open (it was raised and cleared every step), and clears
    as "undefined" once the value has stayed undefined for UNDEFINED_GRACE_S."""
    from bridge.live.alerts import UNDEFINED_GRACE_S

    rule = AlertRule.parse("ttc<1.5:2.25")
    tracker = AlertTracker([rule], run_id="r")

    def ttc_step(step, value):
        scores = _scores(step, 0.0)
        ttc = np.array([value, np.nan, 9.0])  # (a,b) as given, (b,a) never a follower
        return PairScores(scores.frame, scores.pairs, {**scores.measures, "ttc": ttc})

    nan = float("nan")
    values = [3.0, 1.0, 0.0, nan, 0.0, nan, 0.0, nan] + [nan] * 12
    events = []
    for step, value in enumerate(values, start=1):
        events += [
            (step, m["event"], m.get("reason")) for m in tracker.update(ttc_step(step, value))
        ]
    # raised at 1.0 (step 2); undefined from step 8 on, cleared 1 s (10 steps) later
    assert UNDEFINED_GRACE_S == pytest.approx(1.0)
    assert events == [(2, "raised", None), (18, "cleared", "undefined")]
    # defined again and safe: cleared as below at once, as before
    tracker = AlertTracker([rule], run_id="r")
    got = [
        m["event"]
        for v, st in ((1.0, 1), (nan, 2), (5.0, 3))
        for m in tracker.update(ttc_step(st, v))
    ]
    assert got == ["raised", "cleared"]


def _alert_steps(n_steps=120, seed=6, arrivals=False):
    """Seven agents, one of them gone now and then, with field and TTC that cross
    their alert levels in runs of steps. With ``arrivals``, one agent leaves and a
    new one comes every 8 steps (the tracker meets new ids inside a batch)."""
    from conftest import make_frame

    rng = np.random.default_rng(seed)
    for step in range(n_steps):
        first = step // 8 if arrivals else 0
        ids = [f"v{k}" for k in range(first, first + 7) if k != first + 3 or (step // 10) % 3]
        n = len(ids)
        i, j = np.nonzero(~np.eye(n, dtype=bool))
        frame = make_frame([{"id": a, "x": 5.0 * k} for k, a in enumerate(ids)], step, 0.1 * step)
        hot = (step // 7) % 2 == 0
        field = rng.exponential(8000.0 if hot else 2000.0, i.size)
        ttc = rng.uniform(0.5 if hot else 2.0, 6.0, i.size)
        measures = {"field": field, "ttc": ttc, "distance": np.full(i.size, 10.0)}
        yield PairScores(frame, PairIndex(i.astype(np.int32), j.astype(np.int32)), measures)


@pytest.mark.parametrize("arrivals", [False, True])
@pytest.mark.parametrize("sizes", [(120,), (5, 1, 32, 32, 20, 30)])
def test_alerts_of_steps_handed_over_together_are_those_of_one_at_a_time(sizes, arrivals):
    from conftest import batch_of

    steps = list(_alert_steps(arrivals=arrivals))
    rules = default_alert_rules()
    one = AlertTracker(rules, run_id="r", max_active=6)  # some crossings suppressed
    expected = [one.update(scores) for scores in steps]
    together, got, start = AlertTracker(rules, run_id="r", max_active=6), [], 0
    for size in sizes:
        got += together.update_steps(batch_of(steps[start : start + size]))
        start += size
    assert got == expected
    events = [m["event"] for messages in expected for m in messages]
    assert events.count("raised") > 20 and events.count("cleared") > 20
    assert one.suppressed > 0 and together.suppressed == one.suppressed
    assert sum(not messages for messages in expected) > 30  # steps with nothing to say


@pytest.mark.parametrize("arrivals", [False, True])
def test_a_few_hot_pairs_keyed_in_python_alert_as_keyed_with_numpy(monkeypatch, arrivals):
    """The two ways of keying the rows past a clear level give the same messages,
    one step at a time and in batches (suppressions, arrivals and ties included)."""
    from conftest import batch_of

    from bridge.live import alerts

    steps = list(_alert_steps(arrivals=arrivals))
    rules = default_alert_rules()

    def messages(few_rows):
        monkeypatch.setattr(alerts, "FEW_HOT_ROWS", few_rows)
        one = AlertTracker(rules, run_id="r", max_active=6)
        batched = AlertTracker(rules, run_id="r", max_active=6)
        got = [one.update(scores) for scores in steps]
        for start in range(0, len(steps), 16):
            got += batched.update_steps(batch_of(steps[start : start + 16]))
        return got, one.suppressed + batched.suppressed

    in_numpy, in_python = messages(-1), messages(10**9)
    assert in_python == in_numpy
    assert sum(len(m) for m in in_numpy[0]) > 80 and in_numpy[1] > 0


def test_two_rules_on_one_measure_each_keep_their_own_alerts():
    """Two levels of ``field``: together they raise and clear what each raises and
    clears alone (the open alerts were once kept per measure, so the second rule's
    hot pairs replaced the first's)."""
    values = [0, 25000, 60000, 40000, 15000, 30000, 5000, 70000, 0]
    low, high = AlertRule.parse("field>20000:10000"), AlertRule.parse("field>50000:35000")

    def events(rules):
        tracker = AlertTracker(rules, run_id="r")
        got = [m for step, v in enumerate(values, 1) for m in tracker.update(_scores(step, v))]
        return [(m["rule"], m["step"], m["event"]) for m in got], tracker

    alone_low, _ = events([low])
    alone_high, _ = events([high])
    both, tracker = events([low, high])
    assert alone_low == [
        ("field>20000:10000", 2, "raised"),
        ("field>20000:10000", 7, "cleared"),
        ("field>20000:10000", 8, "raised"),
        ("field>20000:10000", 9, "cleared"),
    ]
    assert alone_high == [
        ("field>50000:35000", 3, "raised"),
        ("field>50000:35000", 5, "cleared"),
        ("field>50000:35000", 8, "raised"),
        ("field>50000:35000", 9, "cleared"),
    ]
    assert sorted(both, key=lambda e: (e[1], e[0])) == sorted(
        alone_low + alone_high, key=lambda e: (e[1], e[0])
    )
    assert tracker.open_alerts == 0 and tracker.raised == 4 and tracker.cleared == 4


def test_alert_rules_parse_and_refuse():
    rule = AlertRule.parse("ttc<1.5", columns=["ttc"])
    assert not rule.higher_is_riskier and rule.clear == pytest.approx(2.25)
    # a negative level (a signed margin): the default clear is on the safe side too
    margin = AlertRule.parse("rss_lon_margin<-0.5")
    assert not margin.higher_is_riskier and margin.clear == pytest.approx(-0.25)
    assert AlertRule.parse("rss_lon_margin>-2").clear == pytest.approx(-3.0)
    assert AlertRule.parse("field>0").clear == 0.0
    assert AlertRule.parse("field>=100:50").clear == 50
    for bad in ("field", "field>x", "bogus>1", "field>10:20", "field>inf"):
        with pytest.raises(ZenohConfigError):
            AlertRule.parse(bad)
    assert {r.column for r in default_alert_rules()} <= set(COLUMNS)


def test_top_rows_follow_the_direction_of_the_measure():
    scores = synthetic_step(200)
    table = pairs_arrow(scores, pairs_schema(list(COLUMNS)))
    table = table.replace_schema_metadata(
        {"risknet.columns": json.dumps(column_metadata(table.column_names))}
    )
    best = top_rows(table, "field", 5).column("field").to_pylist()
    assert best == sorted(table.column("field").to_pylist(), reverse=True)[:5]
    closest = top_rows(table, "distance", 3).column("distance").to_pylist()
    assert closest == sorted(table.column("distance").to_pylist())[:3]


# -- sessions -----------------------------------------------------------------------
def test_default_port_taken_falls_back_to_a_free_one(monkeypatch):
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        port = blocker.getsockname()[1]
        monkeypatch.setenv(PORT_ENV, str(port))
        with LiveBus.open() as bus:
            assert bus.listen and bus.listen[0] != f"tcp/127.0.0.1:{port}"
            assert bus.notes and "taken" in bus.notes[0]
            assert "--connect" in bus.subscribe_hint()
        with pytest.raises(ZenohConfigError):
            LiveBus.open(listen=[f"tcp/127.0.0.1:{port}"]).close()
    with pytest.raises(ZenohConfigError):
        LiveBus.open(connect=["not an endpoint"])


def test_sink_publishes_answers_queries_and_holds_a_token():
    """In-process sink and subscriber (two sessions): every topic, state by key and selector."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    from bridge.sim.session import StepState

    with LiveBus.open(listen=[endpoint]) as bus:
        with RiskSubscriber("risknet/unit/**", connect=[endpoint]) as sub:
            rule = AlertRule.parse("field>0:0")
            sink = ZenohSink(bus.session, "unit", alerts=[rule], budget=None)
            wait_for(lambda: "unit" in sub.alive_runs(), 10, "the token")
            wait_for(lambda: sink.subscribed("pairs"), 10, "matching")
            base = synthetic_step(300)
            for k in range(1, 13):
                frame = dataclasses.replace(base.frame, step=k, time=k * 0.1)
                scores = PairScores(frame=frame, pairs=base.pairs, measures=base.measures)
                sink.write(StepState(frame, ()), scores)
                wait_for(lambda: not sink.queued_steps, 10, "the hand-off queue")
            wait_for(lambda: sink.published["pairs"] == 12, 10, "the publisher thread")
            pairs = sub.query_state("unit", "pairs")
            agents = sub.query_state("unit", "agents")
            assert pairs.num_rows == 300 and pairs.column("step").to_pylist()[0] == 12
            assert agents.num_rows == base.frame.n and agents.schema.names == AGENTS_SCHEMA.names
            replies = list(bus.session.get("risknet/unit/state?table=agents", timeout=5))
            assert len(replies) == 1 and str(replies[0].ok.key_expr) == "risknet/unit/state"
            assert decode_ipc(replies[0].ok.payload.to_bytes()).num_rows == base.frame.n
            sink.close("completed")
            wait_for(lambda: "unit" not in sub.alive_runs(), 10, "the token to go")
            got = list(sub.messages(timeout=1.0))
    topics = [m.topic for m in got]
    assert topics.count("pairs") == 12 and topics.count("agents") == 12
    assert "alerts" in topics and "status" in topics
    assert [m.step for m in got if m.topic == "pairs"] == list(range(1, 13))
    table = next(m for m in got if m.topic == "pairs").table()
    assert table.schema.names == pairs_schema(list(COLUMNS)).names
    final = [m.data() for m in got if m.topic == "status"][-1]
    assert final["final"] and final["status"] == "completed"
    assert all(m.latency_s is not None and m.latency_s >= -0.01 for m in got if m.is_table)


def test_a_sink_that_fails_to_start_undeclares_what_it_declared_and_stops_its_thread():
    """The token's declaration fails (the last step): the publishers, listeners and
    queryable made before it are undeclared and the publisher thread ends, since the
    session outlives the sink (a campaign's runs share one)."""
    import threading

    undeclared = []

    class Recorded:  # a real Zenoh entity that notes its undeclare
        def __init__(self, name, entity):
            self.name, self.entity = name, entity

        def __getattr__(self, attr):
            return getattr(self.entity, attr)

        def declare_matching_listener(self, callback):
            return Recorded("listener", self.entity.declare_matching_listener(callback))

        def undeclare(self):
            undeclared.append(self.name)
            self.entity.undeclare()

    class NoLiveliness:  # the real session, but the token cannot be declared
        def __init__(self, session):
            self.session = session

        def declare_publisher(self, key, **kw):
            return Recorded("publisher", self.session.declare_publisher(key, **kw))

        def declare_queryable(self, key, handler, **kw):
            return Recorded("queryable", self.session.declare_queryable(key, handler, **kw))

        def liveliness(self):
            raise RuntimeError("liveliness refused (test)")

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with LiveBus.open(listen=[endpoint]) as bus:
        with pytest.raises(RuntimeError, match="liveliness refused"):
            ZenohSink(NoLiveliness(bus.session), "fails", budget=None)
        assert not [t for t in threading.enumerate() if t.name == "zenoh-fails"]
        kinds = {name: undeclared.count(name) for name in set(undeclared)}
        assert kinds["queryable"] == 1 and kinds["publisher"] >= 4 and kinds["listener"] >= 2


def test_latency_benchmark_runs():
    result = latency(pairs=2000, messages=10, rate_hz=50.0, warmup=2)
    assert 5 <= result["received"] <= 10  # DROP under congestion: a busy machine may lose some
    handoff, put = result["handoff_to_decoded_ms"], result["put_to_decoded_ms"]
    # per message, the hand-off comes before the put (encoding lies between), which
    # comes before the decode: so every percentile keeps that order
    assert 0 < put["p50"] <= handoff["p50"] and put["p99"] <= handoff["p99"]
    assert handoff["p50"] <= handoff["p99"] < 10_000
    assert result["payload_kib"] > 2000 * 16 * 4 / 1024 / 4  # 2,000 rows of 16+ measures


# -- real runs ------------------------------------------------------------------------
def _cli(*args):
    return [sys.executable, "-m", "bridge.cli", *map(str, args)]


@pytest.mark.sumo
def test_run_and_subscriber_in_two_processes(tmp_path):
    """A run publishing, `risknet subscribe --json` counting, this process querying."""
    sub_ep = f"tcp/127.0.0.1:{free_port()}"
    run_ep = f"tcp/127.0.0.1:{free_port()}"
    run_id = "live-two-procs"
    out = tmp_path / "data"
    sub = subprocess.Popen(
        _cli("subscribe", f"risknet/{run_id}/**", "--json", "--listen", sub_ep,
             "--until-done", "--timeout", 120),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    port = int(sub_ep.rsplit(":", 1)[1])
    wait_for(lambda: _port_open(port), 30, "the subscriber to listen")
    run = subprocess.Popen(
        # --zenoh-budget 1: this test is about content, so publish every step. Paced to
        # 3 s of wall time at least, so the run outlives this process's connecting on a
        # fast machine too (headless it was over 0.7 s after the token appeared).
        _cli("run", "highway", "--duration", 30, "--out", out, "--run-id", run_id,
             "--no-progress", "--connect", sub_ep, "--listen", run_ep, "--zenoh-budget", 1,
             "--realtime", 10),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    # Connect once the run listens (the session opens before the scenario is built).
    run_port = int(run_ep.rsplit(":", 1)[1])
    wait_for(lambda: _port_open(run_port) or run.poll() is not None, 60, "the run to listen")
    with RiskSubscriber(f"risknet/{run_id}/**", connect=[run_ep], max_pending=10) as me:
        wait_for(lambda: run_id in me.alive_runs() or run.poll() is not None, 60, "the token")
        assert run_id in me.alive_runs(), run.communicate()[1]
        wait_for(lambda: _has_state(me, run_id), 30, "a first step")
        state = me.query_state(run_id, "pairs")
        agents = me.query_state(run_id, "agents")
        run_out, run_err = run.communicate(timeout=120)
        assert run.returncode == 0, run_err
        wait_for(lambda: run_id not in me.alive_runs(), 10, "the token to disappear")
    sub_out, sub_err = sub.communicate(timeout=60)
    assert sub.returncode == 0, sub_err
    assert f"run highway {run_id}" in run_out and f"risknet/{run_id}/**" in run_out

    parquet = read_table(out, "pairs")
    assert state.schema.names == parquet.schema.names[: len(state.schema.names)]
    assert set(parquet.schema.names) - set(state.schema.names) <= {"scenario", "run"}
    assert agents.num_rows > 0 and state.num_rows > 0
    assert set(state.column("step").to_pylist()) == {int(state.schema.metadata[b"risknet.step"])}

    lines = [json.loads(line) for line in sub_out.splitlines()]
    by_topic = {}
    for line in lines:
        by_topic.setdefault(line["topic"], []).append(line)
    assert [x["data"]["alive"] for x in by_topic["alive"]] == [True, False]
    assert by_topic["status"][-1]["data"]["final"] is True
    seen = {}
    for line in by_topic["pairs"]:
        assert len(line["data"]) == line["rows"]  # every pairs message was decoded
        assert line["step"] not in seen
        seen[line["step"]] = line["rows"]
    assert len(seen) >= 20  # DROP may lose some under load; never most of them
    steps = np.array(parquet.column("step").to_numpy())
    counts = dict(zip(*np.unique(steps, return_counts=True), strict=True))
    assert all(seen[s] == counts.get(s, 0) for s in seen)
    run_rows = read_table(out, "pairs").num_rows
    assert run_rows == sum(counts.values())


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _has_state(sub: RiskSubscriber, run_id: str) -> bool:
    try:
        sub.query_state(run_id, "pairs", timeout=1.0)
        return True
    except LookupError:
        return False


@pytest.mark.sumo
def test_slow_subscriber_loses_only_live_messages(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "live-slow"
    stats = tmp_path / "stats"
    sleeper = SubscriberProcess("sleep", f"risknet/{run_id}/**", listen=endpoint, sleep=0.1)
    try:
        proc = risknet(
            "run", "highway", "--duration", 10, "--out", tmp_path / "data", "--run-id", run_id,
            "--no-progress", "--connect", endpoint,
            env={STATS_ENV: str(stats)},
        )  # fmt: skip
        got = sleeper.result(timeout=30, stop=True)
    finally:
        sleeper.kill()
    assert "warning" not in proc.stderr
    sink = json.loads((stats / f"{run_id}.json").read_text())
    assert sink["steps"] == 100
    runs = pq.read_table(tmp_path / "data" / "runs.parquet").to_pylist()
    assert runs[0]["status"] == "completed" and runs[0]["steps"] == 100
    assert read_table(tmp_path / "data", "pairs").num_rows == runs[0]["pairs_scored"]
    # The sleeper takes 10 messages a second: the rest were lost live only.
    sent = sum(sink["published"].values())
    assert 0 < got["count"] < sent
    assert (
        sink["published"]["pairs"] + sink["skipped_over_budget"].get("pairs", 0)
        == 100 - sink["dropped_steps"]
    )


@pytest.mark.sumo
def test_unreachable_connect_warns_once_or_fails_when_required(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = risknet(
        "run", "roundabout", "--duration", 5, "--out", tmp_path / "a", "--no-progress",
        "--connect", endpoint,
    )  # fmt: skip
    warnings = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(warnings) == 1 and "cannot reach" in warnings[0] and "warning" in warnings[0]
    assert read_table(tmp_path / "a", "pairs").num_rows > 0
    proc = risknet(
        "run", "roundabout", "--duration", 5, "--out", tmp_path / "b", "--no-progress",
        "--connect", endpoint, "--require-zenoh", check=False,
    )  # fmt: skip
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "cannot reach" in proc.stderr and not (tmp_path / "b").exists()


def test_bad_live_options_are_user_errors(tmp_path, capsys):
    from bridge.cli import main

    for args in (
        ["run", "highway", "--alert", "bogus>1"],
        ["run", "highway", "--alert", "field>10:20"],
        ["run", "highway", "--listen", "nonsense"],
        ["run", "highway", "--zenoh-budget", "0"],
        ["run", "highway", "--zenoh-config", str(tmp_path / "missing.json5")],
        ["subscribe", "--top", "0"],
        ["subscribe", "--timeout", "nan"],  # would never expire
        ["subscribe", "--timeout", "-1"],
        ["subscribe", "risknet/a//b"],
        ["subscribe", "--connect", "tcp/999.1.1.1:1"],  # no such address
        ["subscribe", "--connect", "tcp/127.0.0.1:70000"],
        ["run", "highway", "--connect", "tcp/bad_host:7447"],
    ):
        out = tmp_path / "out"
        extra = ["--out", str(out)] if args[0] == "run" else []
        assert main([*args, *extra]) == 2, args
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("risknet: error:"), (args, lines)
        assert not out.exists()


def test_a_subscriber_that_reaches_no_run_says_so():
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    proc = risknet("subscribe", "--connect", endpoint, "--timeout", 1, "--json", check=False)
    assert proc.returncode == 1 and proc.stdout == ""
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("risknet subscribe: reached no run on risknet/**") and endpoint in last


@pytest.mark.sumo
def test_no_zenoh_publishes_nothing(tmp_path):
    env_port = free_port()
    with RiskSubscriber("risknet/**", connect=[f"tcp/127.0.0.1:{env_port}"]) as sub:
        proc = risknet(
            "run", "roundabout", "--duration", 3, "--out", tmp_path / "d", "--no-progress",
            "--no-zenoh", env={PORT_ENV: str(env_port)},
        )  # fmt: skip
        assert not [ln for ln in proc.stdout.splitlines() if ln.startswith("zenoh:")]
        assert sub.recv(timeout=0.5) is None
        # the control: this subscriber does hear whatever listens on that port
        with LiveBus.open(listen=[f"tcp/127.0.0.1:{env_port}"]) as bus:
            heard = None
            deadline = time.monotonic() + 30
            while heard is None and time.monotonic() < deadline:
                bus.session.put("risknet/probe/status", b'{"status": "probe"}')
                heard = sub.recv(timeout=0.5)
        assert heard is not None and heard.topic == "status"


@pytest.mark.sumo
def test_a_forecasting_run_publishes_its_forecasts(tmp_path):
    """A run with --forecast in another process; this process hears risknet/R/forecast.

    Paced (``--realtime 2``): unpaced, the stepping thread outran the publisher on a
    busy machine and the sink dropped most forecast steps, as it is meant to (it
    never stalls the run), which is not what this test is about."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "live-forecast"
    with RiskSubscriber(f"risknet/{run_id}/forecast", listen=[endpoint], max_pending=1000) as sub:
        risknet(
            "run", "highway", "--duration", 4, "--out", tmp_path / "d", "--run-id", run_id,
            "--no-progress", "--connect", endpoint, "--zenoh-budget", 1,
            "--forecast", "--forecast-model", "cv", "--realtime", 2,
        )  # fmt: skip
        tables = [msg.table() for msg in sub.messages(timeout=5.0, topics={"forecast"})]
    assert len(tables) >= 10  # 20 forecast times; DROP may lose some, never most
    table = tables[-1]
    assert table.schema.names[:4] == ["step", "time", "agent_id", "mode"]
    assert {"x", "y", "sxx", "sxy", "syy", "prob", "risk_forecast"} <= set(table.schema.names)
    frame = table.to_pandas()
    assert set(frame["k"]) == set(range(1, 26))  # 25 horizon steps per agent and mode
    # each agent's R_i equals the agents table's at that forecast time
    agents = read_table(tmp_path / "d", "agents").to_pandas()
    at = agents[(agents["time"] - frame["time"].iloc[0]).abs() < 1e-6]
    stored = at.set_index(at["agent_id"].astype(str))["risk_forecast"]
    live = frame.groupby(frame["agent_id"].astype(str))["risk_forecast"].first()
    assert np.allclose(live.to_numpy(), stored.loc[live.index].to_numpy())
