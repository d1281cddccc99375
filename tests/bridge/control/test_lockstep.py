"""Lock-step control with real processes over loopback: ``risknet run --controller`` in
one, the controller in another (examples/controller_acc.py, or this test process)."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pytest
import zenoh
from helpers import TGKILL_HERE, read_table, risknet, sigterm_to_a_thread, sorted_table

pytestmark = pytest.mark.sumo  # real SUMO runs in their own processes

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "controller_acc.py"
ACC_EVENT = "cut_in:target=eb.3,at=3,reaction_time=0.1"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_with_acc(out: Path, log: Path) -> subprocess.CompletedProcess:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    controller = subprocess.Popen(
        [sys.executable, EXAMPLE, "--listen", endpoint, "--vehicle", "eb.3", "--log", log],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready = controller.stdout.readline()  # printed once its queryable is declared
        assert "answering risknet/acc" in ready, controller.stderr.read()
        args = ["--duration", "25", "--seed", "1", "--out", out, "--run-id", "acc"]
        args += ["--connect", endpoint, "--require-zenoh", "--controller", "risknet/acc"]
        return risknet("run", "highway", *args, "--event", ACC_EVENT, "--no-progress")
    finally:
        controller.terminate()
        controller.wait(timeout=30)


@pytest.mark.skipif(not TGKILL_HERE, reason="tgkill(2) by its x86_64 syscall number")
def test_the_acc_example_stops_on_a_sigterm_taken_by_another_thread():
    # its main thread waited with no timeout for an Event the SIGTERM handler would set,
    # and a SIGTERM handed to one of Zenoh's threads never woke it
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, EXAMPLE, "--listen", endpoint, "--vehicle", "eb.3"]
    assert sigterm_to_a_thread(argv, "answering risknet/acc") == 0


def test_the_acc_example_drives_its_vehicle_and_same_seed_same_controller_same_tables(tmp_path):
    run_with_acc(tmp_path / "a", tmp_path / "a.jsonl")
    log = [json.loads(line) for line in (tmp_path / "a.jsonl").read_text().splitlines()]
    agents = read_table(tmp_path / "a", "agents").to_pandas()
    me = agents[agents.agent_id == "eb.3"].set_index("step").sort_index()
    # each command is the speed after the next step, exactly
    commanded = {r["step"] + 1: r["command"] for r in log if r["step"] + 1 in me.index}
    assert len(commanded) > 100
    steps = sorted(commanded)
    np.testing.assert_array_equal(me.speed[steps].to_numpy(), [commanded[s] for s in steps])
    # marked from the first command on, and no other agent is
    assert me.controlled[steps].all() and not me.controlled[me.index <= log[0]["step"]].any()
    assert set(agents.agent_id[agents.controlled].astype(str)) == {"eb.3"}
    events = read_table(tmp_path / "a", "events").to_pandas()
    assert events.target.tolist() == ["eb.3"] and events.status.tolist() == ["fired"]
    assert any(r["braked_on_risk"] for r in log)  # the cut-in's risk reached the controller
    run_with_acc(tmp_path / "b", tmp_path / "b.jsonl")
    assert (tmp_path / "a.jsonl").read_text() == (tmp_path / "b.jsonl").read_text()
    for table, keys in (
        ("agents", ["step", "agent_id"]),
        ("pairs", ["step", "ego_id", "other_id"]),
    ):
        a, b = sorted_table(tmp_path / "a", table, keys), sorted_table(tmp_path / "b", table, keys)
        assert a.equals(b), table


class Controller:
    """A controller in this process: ``answer(agents, step)`` gives each reply's bytes."""

    def __init__(self, answer) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        self.session = zenoh.open(cfg)
        self.answer, self.queries = answer, 0
        self.queryable = self.session.declare_queryable("test/ctl", self._on_query)

    def _on_query(self, query) -> None:
        import pyarrow as pa

        with query:
            agents = pa.ipc.open_stream(query.payload.to_bytes()).read_all()
            step = int(agents.schema.metadata[b"risknet.step"])
            self.queries += 1
            reply = self.answer(agents, step)
            if isinstance(reply, Exception):
                query.reply_err(str(reply))
            else:
                query.reply("test/ctl", reply)

    def close(self) -> None:
        self.session.close()


def controlled_run(out: Path, answer, *extra: str, duration: float = 1.0, scenario="highway"):
    controller = Controller(answer)
    try:
        return risknet("run", scenario, "--duration", duration, "--out", out, "--no-progress",
                       "--connect", controller.endpoint, "--require-zenoh",
                       "--controller", "test/ctl", *extra, check=False)  # fmt: skip
    finally:
        controller.close()


def test_poses_added_vehicles_lane_changes_and_release_are_carried_out(tmp_path):
    poses = {}  # step -> (x, y) commanded for the external vehicle "ext"
    turn = {}  # eb.init0's lane index before and after its commanded lane change

    def answer(agents, step):
        ids = agents.column("agent_id").to_pylist()
        if step < 5:
            return b"[]"
        x = 600.0 + 2.0 * (step - 5)  # ahead of the initial vehicles, out of their way
        poses[step + 1] = (x, -10.25)
        commands = [{"agent_id": "ext", "x": x, "y": -10.25, "heading": 0.0, "speed": 20.0}]
        if step == 5:
            commands[0].update(add=True, kind="truck", length=10.0, width=2.5)
        if "wb.init1" in ids and step == 6:
            commands.append({"agent_id": "wb.init1", "speed": 5.0})
        if step == 20:
            commands.append({"agent_id": "wb.init1", "release": True})
        if step == 25:  # eb.init0 to a neighbouring lane, whichever side has one
            lane = agents.column("lane").to_pylist()[ids.index("eb.init0")]
            index = int(lane.rsplit("_", 1)[1])
            turn["from"], turn["to"] = index, index + (1 if index == 0 else -1)
            side = "left" if turn["to"] > index else "right"
            commands.append({"agent_id": "eb.init0", "lane_change": side})
        return json.dumps(commands).encode()

    proc = controlled_run(tmp_path, answer, duration=8.0)
    assert proc.returncode == 0, proc.stderr
    agents = read_table(tmp_path, "agents").to_pandas()
    ext = agents[agents.agent_id == "ext"].set_index("step")
    steps = sorted(set(poses) & set(ext.index))
    assert len(steps) > 20
    np.testing.assert_allclose(ext.x[steps], [poses[s][0] for s in steps], atol=1e-6)
    np.testing.assert_allclose(ext.y[steps], [poses[s][1] for s in steps], atol=1e-6)
    assert ext.controlled.all() and (ext.kind == "truck").all() and (ext.length == 10.0).all()
    slow = agents[agents.agent_id == "wb.init1"].set_index("step")
    assert slow.speed[8] == pytest.approx(5.0) and slow.controlled[8]
    assert not slow.controlled[22] and slow.speed[25] > 5.0  # released: SUMO accelerates it
    turned = agents[agents.agent_id == "eb.init0"].set_index("step").sort_index().lane.astype(str)
    assert turned[25] == f"eb_{turn['from']}" and turned.iloc[-1] == f"eb_{turn['to']}"


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        (b'[{"agent_id": "ghost", "speed": 3}]', "command for unknown agent 'ghost'"),
        (b'[{"agent_id": "eb.init1", "x": 5000, "y": 5000, "heading": 0}]', "off the network"),
        (ValueError("the planner crashed"), "answered with an error: the planner crashed"),
    ],
)
def test_a_bad_reply_ends_the_run_failed_with_one_line_and_readable_data(tmp_path, reply, message):
    # (malformed JSON or Arrow takes the same way out: tests/bridge/control/test_commands.py)
    proc = controlled_run(tmp_path, lambda agents, step: reply if step >= 3 else b"[]")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    runs = ds.dataset(tmp_path / "runs.parquet").to_table().to_pylist()
    assert [r["status"] for r in runs] == ["failed"] and message in runs[0]["error"]
    # what was stepped is on disk, down to the step the failing query carried
    steps = read_table(tmp_path, "agents").column("step").to_numpy()
    assert sorted(set(steps)) == [1, 2, 3]


def test_no_controller_in_time_ends_the_run_failed(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = risknet("run", "highway", "--duration", "1", "--out", tmp_path, "--no-progress",
                   "--listen", endpoint, "--controller", "nobody/here",
                   "--controller-timeout", "0.5", check=False)  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert (
        "controller nobody/here: no queryable matched it in 0.5 s (start the controller" in lines[0]
    )
    runs = ds.dataset(tmp_path / "runs.parquet").to_table().to_pylist()
    assert runs[0]["status"] == "failed"


def test_a_slow_controller_is_a_timeout_too(tmp_path):
    release = threading.Event()

    def answer(agents, step):
        if step >= 2:
            release.wait(60)  # past the run's timeout: the run gives up first
        return b"[]"

    # 2 s, not less: the answers to steps 0 and 1 come from this process's Zenoh
    # callback, which a busy machine may hold up for a good part of a second
    try:
        proc = controlled_run(tmp_path, answer, "--controller-timeout", "2")
    finally:
        release.set()
    assert proc.returncode == 2 and "no reply within 2 s (step 2" in proc.stderr
    assert not math.isnan(read_table(tmp_path, "agents").column("x").to_numpy()[0])


# A controller in its own process that answers steps 1 and 2, then dies holding the
# query of step 3 (a crash: no reply, no goodbye).
DYING_CONTROLLER = """
import json, os, sys
import pyarrow as pa
import zenoh

cfg = zenoh.Config()
cfg.insert_json5("mode", '"peer"')
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
session = zenoh.open(cfg)

def on_query(query):
    agents = pa.ipc.open_stream(query.payload.to_bytes())
    if int(agents.schema.metadata[b"risknet.step"]) >= 3:
        os._exit(3)
    with query:
        query.reply("test/dying", b"[]")

session.declare_queryable("test/dying", on_query)
print("ready", flush=True)
sys.stdin.read()
"""


def test_a_controller_that_has_gone_is_named_so_not_a_timeout(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    controller = subprocess.Popen(
        [sys.executable, "-c", DYING_CONTROLLER, endpoint],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert controller.stdout.readline().strip() == "ready", controller.stderr.read()
        # a timeout this long would fail the test's own time limit if the run waited it out
        proc = risknet("run", "highway", "--duration", "2", "--out", tmp_path, "--no-progress",
                       "--connect", endpoint, "--require-zenoh", "--controller", "test/dying",
                       "--controller-timeout", "600", check=False, timeout=240)  # fmt: skip
    finally:
        controller.stdin.close()
        controller.wait(timeout=30)
    assert controller.returncode == 3  # it did die on the query of step 3
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    gone = "controller test/dying: no queryable matches it any more (the controller has gone)"
    assert f"{gone} (step 3, t = 0.3 s)" in lines[0]
    runs = ds.dataset(tmp_path / "runs.parquet").to_table().to_pylist()
    assert runs[0]["status"] == "failed" and gone in runs[0]["error"]


def test_a_bicycle_pose_is_checked_against_the_lanes_bicycles_use(tmp_path):
    # On the intersection's W_in (default parameters) the bike lane's centre line runs at
    # y = -4.05 and the road lane's at y = -1.62: y = -13.5 is 9.45 m from the first (on
    # the network for a bicycle) and 11.9 m from the second (off it for a car).
    poses = {}

    def answer(agents, step):
        if step < 3:
            return b"[]"
        x = -80.0 + 0.4 * (step - 3)
        poses[step + 1] = x
        command = {"agent_id": "bike", "x": x, "y": -13.5, "heading": 0.0, "speed": 4.0}
        if step == 3:
            command.update(add=True, kind="bicycle")
        return json.dumps([command]).encode()

    proc = controlled_run(tmp_path, answer, scenario="intersection")
    assert proc.returncode == 0, proc.stderr
    agents = read_table(tmp_path, "agents").to_pandas()
    bike = agents[agents.agent_id == "bike"].set_index("step")
    assert (bike.kind == "bicycle").all() and bike.controlled.all()
    steps = sorted(set(poses) & set(bike.index))
    assert len(steps) >= 5 and steps[0] == 4
    np.testing.assert_allclose(bike.x[steps], [poses[s] for s in steps], atol=1e-6)
    np.testing.assert_allclose(bike.y[steps], -13.5, atol=1e-6)


def test_controller_needs_zenoh(tmp_path):
    proc = risknet("run", "highway", "--no-zenoh", "--controller", "a/b", "--out", tmp_path,
                   check=False)  # fmt: skip
    assert proc.returncode == 2 and "drop --no-zenoh" in proc.stderr
    assert not (tmp_path / "runs.parquet").exists()
