"""Free-running control and real-time pacing, with the run in its own process: commands
published on ``risknet/<run>/control`` are applied at the next step; ``--realtime``
reports its figures in the status messages."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading

import pytest
import zenoh
from helpers import read_table

pytestmark = pytest.mark.sumo  # real SUMO runs in their own processes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_published_commands_drive_a_vehicle_and_realtime_reports_factor_and_lag(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["run", "highway", "--duration", "10", "--realtime", "2", "--run-id", "fr"]
    args += ["--listen", endpoint, "--zenoh-budget", "1", "--out", tmp_path, "--no-progress"]
    run = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen, done = threading.Event(), threading.Event()
    statuses: list[dict] = []

    def on_agents(sample) -> None:
        if b"eb.init1" in sample.payload.to_bytes():
            seen.set()

    def on_status(sample) -> None:
        status = json.loads(sample.payload.to_bytes())
        statuses.append(status)
        if status.get("final"):
            done.set()

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    try:
        line = run.stdout.readline()
        while "zenoh: publishing" not in line:  # the run listens once it prints this
            assert line, run.stderr.read()
            line = run.stdout.readline()
        with zenoh.open(cfg) as session:
            session.declare_subscriber("risknet/fr/agents", on_agents)
            session.declare_subscriber("risknet/fr/status", on_status)
            assert seen.wait(30), "no agents step with eb.init1"
            command = [{"agent_id": "eb.init1", "speed": 7.0}]
            session.put("risknet/fr/control", json.dumps(command))
            assert done.wait(60), "no final status"
        assert run.wait(timeout=60) == 0, run.stderr.read()
    finally:
        if run.poll() is None:
            run.kill()
    agents = read_table(tmp_path, "agents").to_pandas()
    car = agents[agents.agent_id == "eb.init1"].set_index("step").sort_index()
    driven = car[car.controlled]
    assert len(driven) > 10 and (driven.speed == 7.0).all()
    assert not car.controlled.iloc[0]  # taken over while the run was going
    paced = [s["realtime"] for s in statuses if "realtime" in s]
    assert paced and all(p["factor"] == 2.0 for p in paced)
    # on a loaded machine the run may fall behind; it never runs ahead of its schedule
    assert all(p["achieved"] <= 2.0 + 0.05 for p in paced if p["achieved"])
    assert all(p["lag_s"] >= 0 for p in paced)
