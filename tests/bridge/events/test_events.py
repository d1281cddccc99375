"""Long-tail events: catalogue and input checks, geometry, and real SUMO runs.

The heavy validation (every kind over 10 seeds against control runs) is
tools/event_validation.py; these tests check the contracts on short runs.
"""

import json
import math
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from helpers import kill_run_when, read_table, risknet

from bridge.events import EventError, catalogue, parse_event, resolve_events
from bridge.events.geometry import box_gap, box_ttc
from sumo_scenarios import resolve_params

HIGHWAY = {"lanes": 3}
CITY_NO_SIGNALS = resolve_params("city", {"signal_share": 0, "pedestrians": False})
CITY_ALL_ROUNDABOUTS = resolve_params("city", {"signal_share": 0, "roundabout_share": 1})
CITY_ALL_SIGNALS = resolve_params("city", {"signal_share": 1, "roundabout_share": 0})


# -- catalogue and input checks (no SUMO) ---------------------------------------
def test_catalogue_lists_every_kind_with_families_and_params():
    cat = catalogue()
    assert set(cat) == {
        "cut_in",
        "side_merge",
        "rear_cut_in",
        "blocked_lane_change",
        "hard_brake",
        "failed_yield",
        "red_light_run",
        "pedestrian_emergence",
    }
    assert cat["failed_yield"]["families"] == ["intersection", "roundabout", "city"]
    gap = cat["cut_in"]["params"]["gap"]
    assert gap["default"] == 5.0 and gap["minimum"] == 1.0 and gap["maximum"] == 40.0
    for entry in cat.values():
        assert "at" in entry["params"] and entry["description"] and entry["roles"]


def test_resolve_fills_defaults_and_coerces():
    (ev,) = resolve_events("highway", HIGHWAY, ["cut_in:gap=3,lateral_speed=2.5"])
    assert ev.kind == "cut_in" and ev.values["gap"] == 3.0 and ev.values["at"] == 5.0
    assert str(ev).startswith("cut_in:at=5.0,gap=3.0")
    assert parse_event(" hard_brake ") == ("hard_brake", {})


@pytest.mark.parametrize(
    "family, params, text, message",
    [
        ("highway", HIGHWAY, "red_light_run", "does not fit the highway family"),
        ("intersection", {"control": "priority"}, "red_light_run", "signalised"),
        ("intersection", {"control": "signal"}, "failed_yield:variant=minor", "control=priority"),
        ("highway", HIGHWAY, "cut_in:lag=3", "unknown parameter 'lag'"),
        ("highway", HIGHWAY, "cut_in:gap=0.2", "expected a float in [1, 40]"),
        ("highway", HIGHWAY, "cut_in:gap", "expected param=value"),
        ("highway", HIGHWAY, "cutin", "unknown event kind"),
        ("city", CITY_NO_SIGNALS, "red_light_run", "signal_share"),
        ("city", CITY_NO_SIGNALS, "pedestrian_emergence", "pedestrians=true"),
        ("city", CITY_ALL_ROUNDABOUTS, "failed_yield", "every junction here is a roundabout"),
        ("city", CITY_ALL_SIGNALS, "failed_yield:variant=minor", "priority junction"),
    ],
)
def test_resolve_refuses_bad_events(family, params, text, message):
    with pytest.raises(EventError, match=message.replace("[", r"\[").replace("]", r"\]")):
        resolve_events(family, params, [text])


def test_a_table_event_takes_its_parameters_flat_or_under_params():
    # the flat form is a campaign file's table; it used to lose every parameter
    (flat,) = resolve_events("highway", HIGHWAY, [{"kind": "cut_in", "gap": 3.0}])
    (nested,) = resolve_events("highway", HIGHWAY, [{"kind": "cut_in", "params": {"gap": 3.0}}])
    assert flat == nested and flat.values["gap"] == 3.0
    with pytest.raises(EventError, match="unknown parameter 'lag'"):
        resolve_events("highway", HIGHWAY, [{"kind": "cut_in", "lag": 3.0}])
    with pytest.raises(EventError, match="not both"):
        resolve_events("highway", HIGHWAY, [{"kind": "cut_in", "gap": 3, "params": {"at": 2}}])
    with pytest.raises(EventError, match="'params' must be a mapping"):
        resolve_events("highway", HIGHWAY, [{"kind": "cut_in", "params": 3}])


def test_an_event_that_could_not_start_before_the_end_is_refused():
    (ev,) = resolve_events("highway", HIGHWAY, ["cut_in:at=9.9"], duration=10.0)
    assert ev.values["at"] == 9.9
    with pytest.raises(EventError, match=r"at=10 s is not before the end of the run \(10 s\)"):
        resolve_events("highway", HIGHWAY, ["cut_in:at=10"], duration=10.0)
    with pytest.raises(EventError, match="at=5 s"):  # the default trigger time
        resolve_events("highway", HIGHWAY, ["hard_brake"], duration=3.0)


# -- geometry ----------------------------------------------------------------------
def _box(x, y, heading=0.0, vx=0.0, vy=0.0, length=4.0, width=2.0):
    return dict(x=x, y=y, heading=heading, vx=vx, vy=vy, length=length, width=width)


def test_box_gap_and_ttc_exact_cases():
    a = _box(0, 0)
    assert box_gap(a, _box(10, 0)) == pytest.approx(6.0)
    assert box_ttc(a, _box(10, 0, vx=-2.0)) == pytest.approx(3.0)
    # parallel lanes: never touch, gap is the lateral clearance
    assert box_ttc(_box(0, 0, vx=30), _box(0, 3.5, vx=25)) == math.inf
    assert box_gap(_box(0, 0), _box(0, 3.5)) == pytest.approx(1.5)
    # a crossing box (rotated 90 deg) closing from the side
    assert box_ttc(a, _box(0, 10, heading=math.pi / 2, vy=-2.0)) == pytest.approx(3.5)
    # touching already
    assert box_gap(a, _box(3, 0.5)) == 0.0 and box_ttc(a, _box(3, 0.5)) == 0.0
    # diagonal approach: gap shrinks at the closing speed
    b = _box(-10, -10, heading=math.pi / 4, vx=1.0, vy=1.0)
    t = box_ttc(a, b)
    moved = dict(b, x=b["x"] + t, y=b["y"] + t)
    assert box_gap(a, moved) == pytest.approx(0.0, abs=1e-9)
    earlier = dict(b, x=b["x"] + 0.9 * t, y=b["y"] + 0.9 * t)
    assert box_gap(a, earlier) > 0.1


def test_the_ground_truth_ttc_agrees_with_the_engines_2d_ttc(frame_factory):
    # Two methods apart (polygon clipping here, corner-edge tests in the engine) on
    # 300 seeded random encounters: they must give the same time to collision.
    from risknet.baselines.ttc2d import ttc_2d
    from risknet.frame import PairIndex

    rng = np.random.default_rng(7)
    agents = []
    for k in range(600):
        agents.append(
            dict(id=f"a{k}", x=rng.uniform(-30, 30), y=rng.uniform(-30, 30),
                 heading=rng.uniform(-math.pi, math.pi), speed=rng.uniform(0, 15),
                 length=rng.uniform(3, 12), width=rng.uniform(1.5, 2.6))
        )  # fmt: skip
    frame = frame_factory(agents)
    pairs = PairIndex(np.arange(0, 600, 2, dtype=np.int32), np.arange(1, 600, 2, dtype=np.int32))
    engine = ttc_2d(frame, pairs)["ttc_2d"]
    truth = []
    for i, j in zip(pairs.i, pairs.j, strict=True):
        a, b = (
            _box(frame.x[k], frame.y[k], frame.heading[k], frame.vx[k], frame.vy[k],
                 frame.length[k], frame.width[k])
            for k in (i, j)
        )  # fmt: skip
        truth.append(box_ttc(a, b))
    truth = np.array(truth)
    assert np.isfinite(truth).sum() > 30  # enough encounters that do meet
    assert np.array_equal(np.isinf(engine), np.isinf(truth))
    finite = np.isfinite(truth)
    assert engine[finite] == pytest.approx(truth[finite], rel=1e-9, abs=1e-9)


# -- the command line ----------------------------------------------------------------
@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "highway", "--event", "red_light_run"], "does not fit the highway family"),
        (["run", "intersection", "--event", "red_light_run"], "signalised intersection"),
        (["run", "highway", "--event", "cut_in:speed=3"], "unknown parameter 'speed'"),
        (["run", "highway", "--event", "hard_brake:decel=40"], "decel"),
        (["run", "highway", "--event", "cut_in:gap=3,"], "expected param=value"),
        (["run", "roundabout", "--event", "pedestrian_emergence"], "does not fit"),
        (["run", "highway", "--duration", "10", "--event", "cut_in:at=100"], "could never"),
    ],
)
def test_cli_bad_event(tmp_path, args, message):
    out = tmp_path / "out"
    proc = risknet(*args, "--out", out, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("risknet: error:") and message in lines[0]
    assert not out.exists()


def test_scenarios_lists_event_kinds():
    listing = json.loads(risknet("scenarios", "--json").stdout)
    assert set(listing["highway"]["events"]) >= {"cut_in", "hard_brake", "side_merge"}
    assert set(listing["roundabout"]["events"]) == {"failed_yield"}
    assert listing["intersection"]["events"]["red_light_run"]["requires"] == "control=signal"
    text = risknet("scenarios").stdout
    assert "event kinds" in text and "pedestrian_emergence" in text


# -- real SUMO -----------------------------------------------------------------------
def _events(root):
    return read_table(root, "events").to_pandas()


def _one_event(root, family: str, seed: int, duration: float, event: str, *args):
    """Run ``family`` with the one ``event``: its fired row, and the agents table (ids as
    strings)."""
    risknet("run", family, "--duration", duration, "--seed", seed, "--out", root,
            "--no-progress", "--no-zenoh", "--event", event, *args)  # fmt: skip
    (row,) = _events(root).to_dict("records")
    assert row["status"] == "fired", row
    agents = read_table(root, "agents").to_pandas()
    agents["agent_id"] = agents["agent_id"].astype(str)
    return row, agents


def _sorted(root, table, keys):
    frame = read_table(root, table).drop_columns(["run"]).to_pandas()
    for col in frame.columns:
        if isinstance(frame[col].dtype, pd.CategoricalDtype):
            frame[col] = frame[col].astype(str)
    return frame.sort_values(keys).reset_index(drop=True)


@pytest.mark.sumo
def test_same_seed_same_events_same_tables(tmp_path):
    for name in ("a", "b"):
        risknet(
            "run", "highway", "--duration", 25, "--seed", 4, "--out", tmp_path / name,
            "--no-progress", "--event", "cut_in", "--event", "hard_brake:at=8,decel=9",
        )  # fmt: skip
    for table, keys in (
        ("agents", ["step", "agent_id"]),
        ("events", ["event_id"]),
        ("collisions", ["step", "collider", "victim"]),
    ):
        a, b = _sorted(tmp_path / "a", table, keys), _sorted(tmp_path / "b", table, keys)
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    events = _events(tmp_path / "a")
    assert list(events["status"]) == ["fired", "fired"]
    assert events["actor"].notna().all() and events["target"].notna().all()
    runs = pq.read_table(tmp_path / "a" / "runs.parquet").to_pylist()
    logged = json.loads(runs[0]["events"])
    assert [e["kind"] for e in logged] == ["cut_in", "hard_brake"]
    assert logged[1]["params"]["decel"] == 9.0 and logged[1]["event_id"] == "e1"


@pytest.mark.sumo
def test_smaller_cut_in_gap_gives_smaller_min_ttc(tmp_path):
    ttc = {}
    for gap in (3, 20):
        root = tmp_path / f"gap{gap}"
        risknet(
            "run", "highway", "--duration", 35, "--seed", 2, "--out", root, "--no-progress",
            "--event", f"cut_in:gap={gap},speed_diff=3",
        )  # fmt: skip
        (row,) = _events(root).to_dict("records")
        assert row["status"] == "fired"
        ttc[gap] = row["min_ttc"] if row["min_ttc"] is not None else math.inf
    assert ttc[3] < ttc[20], ttc
    assert ttc[3] < 2.0


@pytest.mark.sumo
def test_a_cut_in_starts_at_its_gap_and_speed_difference_with_the_ego_at_its_speed(tmp_path):
    """When the change starts the cutting car is already speed_diff slower than the ego
    and gap metres in front of it, and the ego drives at the speed it had when chosen
    (the cutter's slowing on its left had braked it by up to 18 m/s)."""
    row, agents = _one_event(tmp_path, "highway", 2, 30, "cut_in:speed_diff=6,gap=8")

    def state(vid: str, time: float):
        mine = agents[(agents.agent_id == vid) & ((agents.time - time).abs() < 1e-6)]
        return mine.iloc[0]

    ego, actor = state(row["target"], row["start_time"]), state(row["actor"], row["start_time"])
    assert ego.speed - actor.speed == pytest.approx(6.0, abs=0.2)
    gap = actor.lane_pos - actor.length - ego.lane_pos  # rear of the cutter to the ego's front
    assert 8.0 - 6.0 * 0.1 - 0.1 <= gap <= 8.1  # the closing of one step at most
    assert state(row["target"], row["selected_time"]).speed - ego.speed < 0.5


@pytest.mark.sumo
def test_the_emerging_pedestrian_is_recorded_at_its_walking_speed(tmp_path):
    """The event moves the pedestrian by position across the car lanes; SUMO's speed of
    it was its motion along the lane it was mapped onto (0.28 m/s, and 31.7 m/s on its
    first step), which every measure of its pairs then used."""
    row, agents = _one_event(tmp_path, "intersection", 6, 20, "pedestrian_emergence:walk_speed=2.5")
    mine = agents[agents.agent_id == row["actor"]]
    walking = mine[mine.time > row["start_time"] + 1e-6]
    assert len(walking) > 20
    np.testing.assert_allclose(walking.speed, 2.5, atol=1e-9)
    np.testing.assert_allclose(np.hypot(walking.vx, walking.vy), 2.5, atol=1e-9)
    assert walking.heading.nunique() == 1  # straight across


@pytest.mark.sumo
def test_a_distracted_driver_does_not_brake_for_the_emerging_pedestrian(tmp_path):
    """distracted=true: the driver keeps its speed until past the crossing (SUMO braked
    for the pedestrian as for a leader, so the run was the same as without it)."""
    rows = {}
    for distracted in ("false", "true"):
        event = f"pedestrian_emergence:distracted={distracted}"
        rows[distracted], _ = _one_event(tmp_path / distracted, "intersection", 2, 60, event)
    assert not rows["false"]["collision"]
    assert rows["true"]["collision"] and rows["true"]["target"] == rows["false"]["target"]


@pytest.mark.sumo
def test_blocked_lane_change_closers_drive_at_their_closing_speed(tmp_path):
    """closing_diff sets how fast the vehicles behind the ego come: SUMO capped the speed
    they were given at their own limit, so 5 and 10 gave the same run."""
    top = {}
    for diff in (2, 10):
        event = f"blocked_lane_change:closing_diff={diff}"
        row, agents = _one_event(tmp_path / f"d{diff}", "highway", 1, 20, event)
        during = agents[(agents.time >= row["selected_time"]) & (agents.time <= row["end_time"])]
        closers = json.loads(row["others"])
        assert closers
        top[diff] = during[during.agent_id.isin(closers)].speed.max()
        ego_speed = during[during.agent_id == row["actor"]].speed.iloc[0]
        assert top[diff] > ego_speed + 0.5 * diff  # faster than the ego, past its limit
    assert top[10] > top[2] + 4.0


@pytest.mark.sumo
def test_a_failed_yield_reaches_the_crossing_its_time_gap_after_the_foe(tmp_path):
    """time_gap=1.5: the actor's front crosses the foe's path 1.5 s after the foe's (it
    came 3.4 s after, crawling at 2 m/s: its goal was timed again from each step)."""
    event = "failed_yield:time_gap=1.5"
    row, agents = _one_event(tmp_path, "intersection", 1, 20, event, "--param", "control=priority")
    window = agents[(agents.time >= row["start_time"]) & (agents.time <= row["end_time"])]

    def fronts(vid):
        a = window[window.agent_id == vid].sort_values("time")
        half = 0.5 * a.length.to_numpy()
        xy = np.c_[a.x + half * np.cos(a.heading), a.y + half * np.sin(a.heading)]
        return xy, a.time.to_numpy()

    (pa_, ta), (pb, tb) = fronts(row["actor"]), fronts(row["target"])
    # where the two fronts' tracks cross: the closest pair of their samples
    d = np.hypot(*(pa_[:, None, :] - pb[None, :, :]).transpose(2, 0, 1))
    ia, ib = np.unravel_index(np.argmin(d), d.shape)
    assert d[ia, ib] < 1.5
    assert ta[ia] - tb[ib] == pytest.approx(1.5, abs=0.35)


@pytest.mark.sumo
def test_a_rear_cut_in_overtakes_at_its_speed_difference(tmp_path):
    """The overtaker passes speed_diff faster than the ego: one whose speed limit held it
    at +4.1 m/s (6 asked) at this seed is no longer chosen."""
    row, agents = _one_event(tmp_path, "highway", 4, 60, "rear_cut_in")
    at = agents[(agents.time - row["start_time"]).abs() < 1e-6].set_index("agent_id")
    assert at.loc[row["actor"], "speed"] - at.loc[row["target"], "speed"] >= 6.0 - 0.5


@pytest.mark.sumo
def test_a_red_light_runner_standing_at_the_line_drives_off_and_meets_its_foe(tmp_path):
    """A runner chosen at a standstill waits, then drives off at full acceleration to meet
    the foe (steered to the meeting time, it had crept across at 2 m/s)."""
    row, agents = _one_event(tmp_path, "city", 4, 20, "red_light_run")
    assert "stood at the line and jumps the red" in row["notes"] and "red ('r')" in row["notes"]
    assert row["collision"] or row["min_ttc"] < 1.5
    runner = agents[agents.agent_id == row["actor"]]
    during = runner[(runner.time >= row["start_time"]) & (runner.time <= row["conflict_time"])]
    assert during.speed.iloc[0] < 1.0 and during.speed.max() > 5.0


@pytest.mark.sumo
def test_collision_is_linked_to_its_event_and_skips_are_logged(tmp_path):
    risknet(
        "run", "highway", "--duration", 30, "--seed", 1, "--out", tmp_path, "--no-progress",
        "--event", "blocked_lane_change",
        # a leader at 35 m/s or more followed within 0.3 s: none in this run
        "--event", "hard_brake:to_speed=30,max_headway=0.3",
    )  # fmt: skip
    events = _events(tmp_path).sort_values("event_id").to_dict("records")
    fired, skipped = events
    assert fired["status"] == "fired" and fired["collision"]
    # Scenario 1 wants two closers behind the ego; a run with fewer says so
    closers = json.loads(fired["others"])
    assert len(closers) == 2 or f"{len(closers)} of the 2 vehicles behind" in fired["notes"]
    assert skipped["status"] == "skipped" and "no suitable actor/target pair" in skipped["reason"]
    assert fired["start_time"] <= fired["conflict_time"] <= fired["end_time"]
    collisions = read_table(tmp_path, "collisions").to_pandas()
    mine = collisions[collisions["event_id"] == "e0"]
    assert len(mine) == fired["linked_collisions"] >= 1
    pair = {fired["actor"], fired["target"]}
    assert any({c, v} == pair for c, v in zip(mine["collider"], mine["victim"], strict=True))


@pytest.mark.sumo
def test_a_settled_event_survives_kill_9(tmp_path):
    """A fired event's row is on disk once it has ended (plus the 5 s linking grace),
    not only when the run ends: kill -9 the run after that and the row is there,
    while the event still pending at the kill is not."""
    root = tmp_path / "killed"
    parts = root / "events" / "scenario=highway"
    kill_run_when(
        ["run", "highway", "--duration", 600, "--out", root, "--no-progress",
         "--event", "hard_brake:at=2", "--event", "hard_brake:at=500"],
        lambda: any(parts.glob("run=*/part-*.parquet")), "events part",
    )  # fmt: skip
    (row,) = _events(root).to_dict("records")
    assert row["event_id"] == "e0" and row["status"] == "fired"
    assert row["start_time"] == pytest.approx(2.0) and row["end_time"] > row["start_time"]
    (run,) = pq.read_table(root / "runs.parquet").to_pylist()
    assert run["status"] == "running"  # the run itself died mid-way


SCRIPT = """
import json, sys
from pathlib import Path
from bridge.events import event_hook, resolve_events
from bridge.sim.run import execute_run
from bridge.sim.spec import RunSpec

events = event_hook(resolve_events("highway", {"lanes": 3}, ["cut_in"]))

class Remover:
    removed = None
    def before_step(self, session, step):
        (ev,) = events.injector.events
        if ev.phase == "active" and self.removed is None:
            # the ego leaves mid-event; a plain remove, as a user hook would do it
            # (the session's handle drops its subscription first: libsumo fails the
            # next step on a removed vehicle that is still subscribed)
            session.sumo.vehicle.remove(ev.target)
            self.removed = ev.target
    def after_step(self, state, scores):
        return None
    def close(self, status):
        pass

spec = RunSpec("highway", seed=1, duration=30, out=Path(sys.argv[1]))
summary = execute_run(spec, hooks=[events, lambda context: Remover()])
print(json.dumps({"status": summary.status}))
"""


@pytest.mark.sumo
def test_vehicle_leaving_mid_event_is_handled(tmp_path):
    script = tmp_path / "leave.py"
    script.write_text(textwrap.dedent(SCRIPT))
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "data")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["status"] == "completed"
    (row,) = _events(tmp_path / "data").to_dict("records")
    assert row["status"] == "fired" and row["reason"] == "target left the network"
    assert row["end_time"] is not None and row["end_time"] >= row["start_time"]
    agents = read_table(tmp_path / "data", "agents").to_pandas()
    seen = agents.loc[agents["agent_id"] == row["target"], "time"]
    assert 0 < seen.max() <= row["end_time"] + 1e-9  # gone from the frames after it
    assert agents["time"].max() >= 29.0  # and the run went on to its end


FLAKY_SETUP = """
import json, sys
from pathlib import Path
from bridge.events import event_hook, resolve_events
from bridge.sim.run import execute_run
from bridge.sim.spec import RunSpec

events = event_hook(resolve_events("highway", {"lanes": 3}, ["cut_in"]))

class Breaker:  # the event's first setup call raises, as SUMO does for a vanished vehicle
    lockstep, needs_scores, calls = True, False, 0
    def before_step(self, session, step):
        (ev,) = events.injector.events
        if step == 0:
            real = ev.setup
            def flaky(lib, view, t):
                Breaker.calls += 1
                if Breaker.calls == 1:
                    raise RuntimeError("vehicle vanished (test)")
                return real(lib, view, t)
            ev.setup = flaky
    def after_step(self, state, scores):
        return None
    def close(self, status):
        pass

spec = RunSpec("highway", seed=1, duration=40, out=Path(sys.argv[1]))
summary = execute_run(spec, hooks=[events, lambda context: Breaker()])
print(json.dumps({"status": summary.status, "setup_calls": Breaker.calls}))
"""


@pytest.mark.sumo
def test_an_error_in_a_setup_releases_the_pair_and_the_event_tries_another(tmp_path):
    """An error while a chosen pair is set up releases it, as a timed-out setup does: the
    event fires with a later pair and its ground truth stays its own (it once went to
    done with no end time, unretried, and owned its pair's collisions to the run's end)."""
    script = tmp_path / "flaky.py"
    script.write_text(FLAKY_SETUP)
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "data")],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["status"] == "completed" and out["setup_calls"] > 1
    (row,) = _events(tmp_path / "data").to_dict("records")
    assert row["status"] == "fired" and row["attempts"] >= 2
    assert "RuntimeError: vehicle vanished (test)" in row["notes"]
    assert row["start_time"] >= row["selected_time"] and row["end_time"] >= row["start_time"]
