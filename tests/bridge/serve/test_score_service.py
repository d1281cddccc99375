"""The scoring service with real processes on loopback: ``risknet serve`` in one, the
client (``risknet.client``) in the test, a real SUMO run's stored frame as the query."""

from __future__ import annotations

import re
import socket
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest
from helpers import TGKILL_HERE, read_table, risknet, sigterm_to_a_thread

from risknet.client import ScoreClient, ScoreError, encode_frames


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def service():
    """``risknet serve`` in its own process, small limits; ready once it prints."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["serve", "--listen", endpoint, "--max-agents", "300", "--max-frames", "4"]
    args += ["--max-bytes", "200000"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()  # the service prints once its queryable is declared
    assert "answering risknet/score" in line, proc.stderr.read()
    client = ScoreClient(endpoint)
    yield client
    client.close()
    proc.terminate()
    assert proc.wait(timeout=30) == 0
    assert "answered" in proc.stderr.read()


def three_cars() -> dict:
    return {
        "agent_id": np.array(["a", "b", "c"]),
        "kind": np.array(["car", "car", "truck"]),
        "x": [0.0, 20.0, 40.0],
        "y": [0.0, 0.0, 3.5],
        "vx": [30.0, 20.0, 25.0],
        "vy": [0.0, 0.0, 0.0],
        "heading": [0.0, 0.0, 0.0],
        "length": [4.5, 4.5, 12.0],
        "width": [1.8, 1.8, 2.5],
    }


@pytest.fixture(scope="module")
def stored_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("served")
    risknet("run", "highway", "--duration", "8", "--seed", "3", "--out", out, "--no-zenoh",
            "--no-progress")  # fmt: skip
    return out


@pytest.mark.sumo
def test_returned_pairs_equal_what_the_run_stored_for_the_same_frame(service, stored_run):
    agents, pairs = read_table(stored_run, "agents"), read_table(stored_run, "pairs")
    steps = agents.column("step").to_numpy()
    step = int(np.bincount(steps).argmax())  # the busiest step
    frame = agents.filter(pa.compute.equal(agents.column("step"), step)).drop_columns(
        ["scenario", "run"]
    )
    got = service.score(frame)
    stored = pairs.filter(pa.compute.equal(pairs.column("step"), step))
    stored = stored.drop_columns(["scenario", "run"])
    assert got.schema.remove_metadata() == stored.schema.remove_metadata()
    assert got.num_rows == stored.num_rows > 10

    def rows(table):
        frame = table.to_pandas()
        for column in ("ego_id", "other_id", "ego_kind", "other_kind"):
            frame[column] = frame[column].astype(str)
        return frame.sort_values(["ego_id", "other_id"]).reset_index(drop=True)

    a, b = rows(got), rows(stored)
    for column in a.columns:  # exactly: the same float64 frame through the same engine
        np.testing.assert_array_equal(a[column].to_numpy(), b[column].to_numpy(), err_msg=column)


def test_a_hand_computed_pair_and_the_table_contract(service):
    table = service.score(three_cars())
    assert table.schema.metadata[b"risknet.table"] == b"pairs"
    pairs = {(r["ego_id"], r["other_id"]): r for r in table.to_pylist()}
    # a (30 m/s) 20 m behind b (20 m/s), both 1500 kg cars, b dead ahead (bearing 0):
    # E = 1/2 * 1500*1500/3000 * 10^2 = 37500 J; alpha_lon = (v0 + 30)/(v0 - 20) with
    # the default v0 = 100 m/s: 1.625; alpha_lat = exp(0) = 1; F = 1.625 * 37500 / 20
    ab = pairs[("a", "b")]
    assert ab["energy"] == pytest.approx(37500.0, rel=1e-6)
    assert ab["distance"] == pytest.approx(20.0, rel=1e-6)
    assert ab["alpha_lon"] == pytest.approx(1.625, rel=1e-6)
    assert ab["alpha_lat"] == pytest.approx(1.0, rel=1e-6)
    assert ab["field"] == pytest.approx(3046.875, rel=1e-6)
    # b -> a: a is behind (bearing pi): alpha_lon = (100 - 20)/(100 + 30) = 8/13
    ba = pairs[("b", "a")]
    assert ba["alpha_lon"] == pytest.approx(8 / 13, rel=1e-6)
    assert ba["field"] == pytest.approx(8 / 13 * 37500.0 / 20.0, rel=1e-6)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f.pop("x"), "missing column(s) x"),
        (lambda f: f.update(kind=np.array(["car", "boat", "car"])), "unknown kind 'boat'"),
        (lambda f: f.update(vy=[0.0, float("nan"), 0.0]), "column 'vy' is not finite in row 1"),
        (lambda f: f.update(length=[4.5, -1.0, 12.0]), "column length"),
        (lambda f: f.update(heading=np.array(["n", "e", "s"])), "column 'heading' must be numeric"),
        (lambda f: f.update(agent_id=np.array(["a", "a", "c"])), "duplicate ids"),
        # the pairs table's step is int32: 2^31 is the client's error, named as such
        (lambda f: f.update(step=np.full(3, 2**31)), "step 2.14748e.09 is not a whole number"),
    ],
)
def test_a_bad_frame_gets_an_error_naming_the_column_and_the_service_keeps_serving(
    service, change, message
):
    frame = three_cars()
    change(frame)
    with pytest.raises(
        ScoreError, match=f"frame 0: .*{message.replace('(', '.').replace(')', '.')}"
    ):
        service.score(frame)
    assert service.score(three_cars()).num_rows == 6


def test_a_null_speed_is_derived_from_the_velocity(service):
    # docs/zenoh.md: a null speed is derived from vx, vy, row by row
    columns = {k: np.asarray(v) for k, v in three_cars().items()}
    given = pa.table({**columns, "speed": pa.array([30.0, 20.0, 25.0])})
    nulls = pa.table({**columns, "speed": pa.array([None, 20.0, None], type=pa.float64())})
    assert service.score(nulls).to_pandas().equals(service.score(given).to_pandas())  # NaN = NaN


def test_queries_over_the_limits_or_not_arrow_get_error_replies(service):
    many = {k: np.resize(np.asarray(v), 301) for k, v in three_cars().items()}
    many["agent_id"] = np.array([f"v{k}" for k in range(301)])
    with pytest.raises(ScoreError, match="301 agents, over the limit of 300"):
        service.score(many)
    with pytest.raises(ScoreError, match="more than 4 frames"):
        service.score([three_cars()] * 5)
    session = service.session
    for payload, message in [
        (b"not arrow at all", "not an Arrow IPC stream"),
        (encode_frames(three_cars())[:-40], "unreadable Arrow batch|not an Arrow"),
        (b"\0" * 200_001, "over the limit of 200000"),
    ]:
        replies = list(session.get("risknet/score", payload=payload, timeout=10))
        assert len(replies) == 1 and replies[0].err is not None
        assert re.search(message, replies[0].err.payload.to_string())
    # a compressed batch states its own decompressed size: refused before decoding
    sink = pa.BufferOutputStream()
    table = pa.table({k: v for k, v in three_cars().items()})
    with pa.ipc.new_stream(
        sink, table.schema, options=pa.ipc.IpcWriteOptions(compression="lz4")
    ) as w:
        w.write_table(table)
    replies = list(session.get("risknet/score", payload=sink.getvalue().to_pybytes(), timeout=10))
    assert "compressed Arrow IPC batches are not accepted" in replies[0].err.payload.to_string()
    # several frames, oldest first: the latest is scored (spread out, fewer pairs interact)
    spread = {**three_cars(), "x": [0.0, 50.0, 100.0]}
    assert service.score([spread, three_cars()]).num_rows == 6
    assert service.score([three_cars(), spread]).num_rows == 4
    assert service.score(three_cars()).num_rows == 6


def test_forecast_adds_risk_forecast_as_a_run_computes_it():
    """``--forecast cv``: the reply's risk_forecast equals the run's own code path
    (Forecaster + forecast_risk) on the same frames."""
    from bridge.serve.frames import decode_query
    from bridge.serve.limits import QueryLimits
    from bridge.sim.forecast import Forecaster
    from risknet.config import EngineConfig
    from risknet.engine import score_frame
    from risknet.probabilistic import forecast_risk

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "serve", "--listen", endpoint, "--forecast", "cv"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert "answering risknet/score" in proc.stdout.readline(), proc.stderr.read()
        older = {**three_cars(), "time": [0.0] * 3, "x": [-6.0, 16.0, 35.0]}
        latest = {**three_cars(), "time": [0.2] * 3}
        with ScoreClient(endpoint) as client:
            got = client.score([older, latest]).to_pandas()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    frames = decode_query(encode_frames([older, latest]), QueryLimits())
    scores, engine = score_frame(frames[-1]), EngineConfig()
    forecast = Forecaster("cv", None)(frames)
    risk = forecast_risk(scores.frame, scores.pairs, forecast, engine.field, engine.forecast)
    want = risk["risk_forecast"].astype(np.float32)
    assert np.isfinite(want).all() and want.max() > 0
    ids = scores.frame.agent_id
    assert got.ego_id.astype(str).tolist() == ids[scores.pairs.i].tolist()  # same pair order
    assert got.other_id.astype(str).tolist() == ids[scores.pairs.j].tolist()
    np.testing.assert_array_equal(got.risk_forecast.to_numpy(), want)


def test_a_reply_that_cannot_be_encoded_is_an_error_and_the_service_keeps_serving(monkeypatch):
    # in this process: the service's only worker thread must outlive a failure in the
    # reply's encoding (it ran outside the worker's error handling and ended the thread)
    import bridge.serve.service as service_module
    from bridge.live.bus import LiveBus

    bus = LiveBus.open(listen=[f"tcp/127.0.0.1:{free_port()}"])
    real = service_module.encode_ipc
    calls = []

    def failing_once(table, metadata):
        calls.append(1)
        if len(calls) == 1:
            raise pa.ArrowInvalid("cannot encode (test)")
        return real(table, metadata)

    monkeypatch.setattr(service_module, "encode_ipc", failing_once)
    service = service_module.ScoreService(bus.session)
    try:
        payload = encode_frames(three_cars())
        (first,) = bus.session.get("risknet/score", payload=payload, timeout=10)
        assert "internal error: ArrowInvalid: cannot encode (test)" in first.err.payload.to_string()
        (second,) = bus.session.get("risknet/score", payload=payload, timeout=10)
        assert second.ok is not None
        assert pa.ipc.open_stream(second.ok.payload.to_bytes()).read_all().num_rows == 6
    finally:
        service.close()
        bus.close()


@pytest.mark.skipif(not TGKILL_HERE, reason="tgkill(2) by its x86_64 syscall number")
@pytest.mark.parametrize("command", ["serve", "router"])
def test_a_sigterm_taken_by_another_thread_ends_the_service(command):
    # The kernel delivers a process's signal to any thread; Python runs the handler in
    # the main thread, which slept in a wait with no timeout and was never woken: the
    # service outlived its SIGTERM (2 of 30 under load, always when sent to a thread).
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "bridge.cli", command, "--listen", endpoint]
    assert sigterm_to_a_thread(argv, "Ctrl-C stops") == 0
