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


def free_run(out, run_id: str, duration: float, publish) -> list[dict]:
    """A paced highway run that publishes over Zenoh; once a step with eb.init1 has
    been published, ``publish(session)`` puts its commands. The status messages."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["run", "highway", "--duration", duration, "--realtime", "2", "--run-id", run_id]
    args += ["--listen", endpoint, "--zenoh-budget", "1", "--out", out, "--no-progress"]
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
            session.declare_subscriber(f"risknet/{run_id}/agents", on_agents)
            session.declare_subscriber(f"risknet/{run_id}/status", on_status)
            assert seen.wait(30), "no agents step with eb.init1"
            publish(session)
            assert done.wait(60), "no final status"
        assert run.wait(timeout=60) == 0, run.stderr.read()
    finally:
        if run.poll() is None:
            run.kill()
    return statuses


def test_published_commands_drive_a_vehicle_and_realtime_reports_factor_and_lag(tmp_path):
    def publish(session) -> None:
        session.put("risknet/fr/control", json.dumps([{"agent_id": "eb.init1", "speed": 7.0}]))

    statuses = free_run(tmp_path, "fr", 10, publish)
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


def test_what_a_free_running_run_cannot_follow_is_dropped_counted_and_the_run_goes_on(tmp_path):
    def publish(session) -> None:
        key = "risknet/fd/control"
        session.put(key, b"[{")  # no JSON: the whole message goes
        # a vehicle that is not (or no longer) there: that command goes, the other is kept
        ghost = [{"agent_id": "ghost", "speed": 3.0}, {"agent_id": "eb.init1", "speed": 7.0}]
        session.put(key, json.dumps(ghost))
        # off the network: dropped before it takes the vehicle over
        session.put(key, json.dumps([{"agent_id": "eb.init0", "x": 5e3, "y": 5e3, "heading": 0}]))

    statuses = free_run(tmp_path, "fd", 6, publish)  # exit 0: the run went on
    control = statuses[-1]["control"]
    assert statuses[-1]["final"]
    assert control["applied"] == 1  # eb.init1's speed
    assert control["dropped_messages"] == 1 and control["dropped_commands"] == 2
    assert control["last_dropped"].startswith("step ")
    assert "pose of 'eb.init0' at (5000, 5000)" in control["last_dropped"]
    assert "off the network" in control["last_dropped"]
    agents = read_table(tmp_path, "agents").to_pandas()
    car = agents[agents.agent_id == "eb.init1"].set_index("step").sort_index()
    assert car.controlled.any() and (car.speed[car.controlled] == 7.0).all()
    assert not agents.controlled[agents.agent_id == "eb.init0"].any()
    assert set(agents.agent_id[agents.controlled].astype(str)) == {"eb.init1"}
