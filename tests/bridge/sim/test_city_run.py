"""A small city end to end: Parquet, Zenoh to a subscriber process, encounters, events."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest
from helpers import read_table

EVENTS = ("failed_yield", "red_light_run", "pedestrian_emergence")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Block until something accepts on ``port`` (the subscriber's Zenoh listener)."""
    deadline = time.monotonic() + timeout
    while True:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        if proc.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"the subscriber never listened: {proc.communicate()[1]}")
        time.sleep(0.05)


@pytest.mark.sumo
def test_small_city_end_to_end(tmp_path):
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = "city-e2e"
    cli = [sys.executable, "-m", "bridge.cli"]
    sub = subprocess.Popen(
        [*cli, "subscribe", f"risknet/{run_id}/**", "--json", "--listen", endpoint,
         "--until-done", "--timeout", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    _listening(port, sub)
    out = tmp_path / "data"
    events = [arg for kind in EVENTS for arg in ("--event", kind)]
    run = subprocess.run(
        [*cli, "run", "city", "--duration", "16", "--seed", "1",
         "--out", str(out), "--run-id", run_id, "--no-progress", "--connect", endpoint,
         "--zenoh-budget", "1", *events],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    sub_out, sub_err = sub.communicate(timeout=120)
    assert sub.returncode == 0, sub_err

    row = pq.read_table(out / "runs.parquet").to_pylist()[0]
    assert row["scenario"] == "city" and row["status"] == "completed"
    kinds = json.loads(row["agents_by_kind"])
    assert kinds["car"] > 50 and kinds["pedestrian"] > 0 and kinds["bicycle"] > 0

    # every event fits the city and fires at one of its junctions
    ev = read_table(out, "events").to_pandas().set_index("kind")
    assert set(ev.index) == set(EVENTS)
    assert (ev["status"] == "fired").all(), ev[["status", "reason"]]
    # each made a conflict, not a near-by pass: TTC under 3 s, or within 3 m (a car that
    # brakes in time for the pedestrian is never on a constant-velocity collision course)
    assert ((ev["min_ttc"] < 3.0) | (ev["min_gap"] < 3.0)).all(), ev[["min_ttc", "min_gap"]]
    # the runner's signal as SUMO had it when the run started (not always "red")
    assert re.search(
        r"signal state for the actor at start: (red|yellow|red-yellow) \('[ryu]'\)",
        ev.loc["red_light_run", "notes"],
    ), ev.loc["red_light_run", "notes"]
    assert read_table(out, "encounters").num_rows > 0

    # the subscriber in the other process decoded the same pairs as Parquet holds
    pairs = read_table(out, "pairs").to_pandas()
    per_step = pairs.groupby("step").size().to_dict()
    lines = [json.loads(line) for line in sub_out.splitlines()]
    live = {x["step"]: x["rows"] for x in lines if x["topic"] == "pairs"}
    assert len(live) >= 20 and all(per_step.get(s, 0) == n for s, n in live.items())
    assert [x["data"]["alive"] for x in lines if x["topic"] == "alive"] == [True, False]
