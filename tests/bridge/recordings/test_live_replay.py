"""A replay paced to the wall clock publishes on the run's Zenoh keys: `risknet subscribe`
in a second process sees its steps, which are the steps written to Parquet."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pyarrow.parquet as pq
from helpers import read_table
from synthetic import highd_vehicles, write_highd


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _cli(*args):
    return [sys.executable, "-m", "bridge.cli", *map(str, args)]


def test_realtime_replay_publishes_every_step_to_a_subscriber(tmp_path):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=50, count=3))  # 2 s at 25 Hz
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = "replay-live"
    sub = subprocess.Popen(
        _cli("subscribe", f"risknet/{run_id}/**", "--json", "--listen", endpoint,
             "--until-done", "--timeout", 60),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 30
    while not _listening(port):  # the subscriber's socket is the event waited for
        assert time.monotonic() < deadline and sub.poll() is None, "the subscriber never listened"
        time.sleep(0.05)
    out = tmp_path / "out"
    replay = subprocess.run(
        _cli("replay", tmp_path / "rec", "--format", "highd", "--out", out, "--run-id", run_id,
             "--realtime", "--connect", endpoint, "--zenoh-budget", 1, "--no-progress"),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    sub_out, sub_err = sub.communicate(timeout=60)
    assert sub.returncode == 0, sub_err
    row = pq.read_table(out / "runs.parquet").to_pylist()[0]
    # paced: 50 frames at 25 Hz take at least the 1.96 s from the first to the last
    assert row["wall_time_s"] >= 1.9 and row["steps"] == 50
    lines = [json.loads(line) for line in sub_out.splitlines()]
    pairs = {line["step"]: line["rows"] for line in lines if line["topic"] == "pairs"}
    assert len(pairs) >= 25  # DROP may lose the first steps while the match is made
    stored = read_table(out, "pairs").to_pandas().groupby("step").size().to_dict()
    assert all(stored.get(step, 0) == rows for step, rows in pairs.items())
    statuses = [line for line in lines if line["topic"] == "status"]
    assert statuses[-1]["data"]["final"] is True
