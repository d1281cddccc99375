"""SUMO in a process of its own (bridge.sim.sumo_process): the same tables as one
process, SUMO's errors reported as in one process, no process left behind, and
free-running commands forwarded to it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import zenoh
from helpers import SUMO_FAILS_AT_3S, read_table, sorted_table

from bridge.control import control_hook_factory
from bridge.control.commands import ControlError
from bridge.sim.run import execute_run
from bridge.sim.session import SumoError
from bridge.sim.spec import RunSpec

pytestmark = pytest.mark.sumo


def _sumo_children(parent: int) -> list[int]:
    """The pids of ``parent``'s children that run bridge.sim.sumo_process."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == parent and b"bridge.sim.sumo_process" in cmdline:
            found.append(int(entry.name))
    return found


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"  # a zombie has exited; only its parent's wait is missing


def test_the_same_tables_as_one_process(tmp_path):
    summaries = {}
    for remote in (True, False):
        spec = RunSpec("intersection", duration=20.0, seed=4, out=tmp_path / str(remote),
                       run_id="same", sumo_process=remote)  # fmt: skip
        summaries[remote] = execute_run(spec)
    assert summaries[True].sumo_process and not summaries[False].sumo_process
    assert summaries[True].sumo_process_peak_rss_mb > 0
    assert "waiting for the SUMO process" in summaries[True].phase_time_s
    tables = {"agents": ["step", "agent_id"], "pairs": ["step", "ego_id", "other_id"]}
    for table, keys in tables.items():
        remote = sorted_table(tmp_path / "True", table, keys)
        local = sorted_table(tmp_path / "False", table, keys)
        assert len(remote) > 1000
        assert remote.equals(local), table
    rows = {r: pq.read_table(tmp_path / str(r) / "runs.parquet").to_pylist()[0] for r in summaries}
    for column in ("status", "steps", "agent_steps", "pairs_scored", "agents_by_kind", "teleports"):
        assert rows[True][column] == rows[False][column], column
    assert rows[True]["status"] == "completed" and rows[True]["steps"] == 200


def test_a_refused_start_is_sumo_s_error_and_leaves_nothing(tmp_path):
    spec = RunSpec("intersection", duration=5.0, out=tmp_path / "data",
                   sumo_args=("--no-such-option",), sumo_process=True)  # fmt: skip
    with pytest.raises(SumoError, match="no-such-option"):
        execute_run(spec)
    assert not (tmp_path / "data").exists()
    assert _sumo_children(os.getpid()) == []


def test_a_failing_step_fails_the_run_with_sumo_s_words(tmp_path):
    args = ["run", "intersection", "--duration", "10", "--sumo-args", SUMO_FAILS_AT_3S]
    args += ["--out", tmp_path, "--no-progress", "--no-zenoh"]
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "state" in lines[0], proc.stderr
    row = pq.read_table(tmp_path / "runs.parquet").to_pylist()[0]
    assert row["status"] == "failed" and "SumoError" in row["error"]
    steps = read_table(tmp_path, "agents").column("step").to_numpy()
    assert 0 < steps.max() <= 31  # every step before the failure, readable


def test_a_killed_sumo_process_fails_the_run_cleanly(tmp_path):
    spec = RunSpec("intersection", duration=60.0, out=tmp_path, run_id="k", sumo_process=True)
    killed = []

    def on_step(sim_time: float, agents: int, pairs: int) -> None:
        if sim_time >= 5.0 and not killed:
            (child,) = _sumo_children(os.getpid())
            os.kill(child, signal.SIGKILL)
            killed.append(child)

    with pytest.raises(SumoError, match="ended without a word"):
        execute_run(spec, on_step=on_step)
    row = pq.read_table(tmp_path / "runs.parquet").to_pylist()[0]
    assert row["status"] == "failed" and "SumoError" in row["error"]
    steps = read_table(tmp_path, "agents").column("step").to_numpy()
    assert steps.max() >= 50  # what was taken before the kill is on disk


def test_a_killed_run_takes_its_sumo_process_with_it(tmp_path):
    args = ["run", "intersection", "--duration", "3000", "--out", tmp_path, "--no-progress",
            "--no-zenoh"]  # fmt: skip
    run = subprocess.Popen([sys.executable, "-m", "bridge.cli", *map(str, args)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (children := _sumo_children(run.pid)) or not (tmp_path / "agents").exists():
            assert run.poll() is None, run.stderr.read().decode()
            assert time.monotonic() < deadline, "the run never started stepping"
            time.sleep(0.05)
        run.send_signal(signal.SIGKILL)
        run.wait()
        deadline = time.monotonic() + 30
        while not _gone(children[0]):
            assert time.monotonic() < deadline, "SUMO's process outlived its run"
            time.sleep(0.05)
    finally:
        if run.poll() is None:
            run.kill()


def _drive(tmp_path, command: list[dict]):
    """An intersection run with SUMO in its own process, free-running control on this
    process's Zenoh session; ``command`` is published once the run is at 5 s."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", "[]")
    hooks: list = []
    with zenoh.open(cfg) as z:
        spec = RunSpec("highway", duration=20.0, out=tmp_path, run_id="fr", sumo_process=True)
        factory = control_hook_factory(z, None, created=hooks)
        sent = []

        def on_step(sim_time: float, agents: int, pairs: int) -> None:
            if sim_time >= 5.0 and not sent:
                z.put("risknet/fr/control", json.dumps(command))
                sent.append(sim_time)
                # the command reaches the hook on a Zenoh thread: wait until it has,
                # so that the next step forwards it
                deadline = time.monotonic() + 30
                while not hooks[0]._inbox:
                    assert time.monotonic() < deadline, "the command never arrived"
                    time.sleep(0.001)

        summary = execute_run(spec, hooks=[factory], on_step=on_step)
    return summary


def test_free_running_commands_reach_sumo_in_its_process(tmp_path):
    summary = _drive(tmp_path, [{"agent_id": "eb.init1", "speed": 7.0}])
    assert summary.sumo_process and summary.status == "completed"
    agents = read_table(tmp_path, "agents").to_pandas()
    car = agents[agents.agent_id == "eb.init1"].set_index("step").sort_index()
    driven = car[car.controlled]
    assert len(driven) > 100 and (driven.speed == 7.0).all()
    # forwarded at the step after 5 s, applied within the steps SUMO was ahead
    assert 50 < driven.index.min() <= 51 + 4
    assert not car.controlled.loc[:50].any()


def test_a_bad_command_fails_the_run_with_a_control_error(tmp_path):
    with pytest.raises(ControlError, match="nope"):
        _drive(tmp_path, [{"agent_id": "nope", "speed": 7.0}])
    row = pq.read_table(tmp_path / "runs.parquet").to_pylist()[0]
    assert row["status"] == "failed" and "nope" in row["error"]
