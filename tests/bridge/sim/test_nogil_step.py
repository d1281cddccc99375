"""SUMO's step without the GIL (bridge.sim.nogil_step) and the run's second thread."""

import json
import re
import subprocess
import sys
import textwrap
import threading
from types import SimpleNamespace

import pandas as pd
import pyarrow.parquet as pq
import pytest
from helpers import SUMO_FAILS_AT_3S, read_table, risknet, sorted_table

from bridge.benchmarks.sumo import HIGHWAY_400, param_args
from bridge.sim.finisher import StepFinisher

# Steps 10 s of the e2e highway with a thread counting in a loop; prints the frames' hash,
# in how many of SUMO's steps the counting thread ran, and the step mode.
STEPPING = textwrap.dedent(
    """
    import hashlib, json, sys, tempfile, threading, time
    import numpy as np
    import sumo_scenarios
    from bridge.sim.session import SumoSession, build_sumo_command

    tmp = tempfile.mkdtemp()
    # the e2e highway (~380 vehicles): SUMO's steps of ~15 ms dwarf the GIL's switch
    # interval, the only time the counting thread can get in around a step that holds it
    built = sumo_scenarios.build("highway", {"length": 5000, "demand": 5500}, 3, 10.0, tmp)
    session = SumoSession(build_sumo_command(
        net_file=str(built.net_file), route_files=tuple(map(str, built.route_files)),
        additional_files=tuple(map(str, built.additional_files)),
        scenario_options=tuple(built.sumo_options), step_length=0.1, seed=3, duration=10.0,
    ), log_path=tmp + "/sumo.log", release_gil=sys.argv[1] == "nogil")
    session.start()
    running = [True]
    sys.setswitchinterval(1e-4)  # a thread waiting for the GIL gets it within 0.1 ms
    # The counting thread notes the time every 64 counts.
    notes = []

    def spin():
        clock, note, k = time.perf_counter, notes.append, 0
        while running[0]:
            k += 1
            if k % 64 == 0:
                note(clock())

    spans = []

    def timed(call):  # the interval of SUMO's own step
        def wrapper(*args):
            t0 = time.perf_counter()
            call(*args)
            spans.append((t0, time.perf_counter()))
        return wrapper

    if session.releases_gil:
        session._nogil = timed(session._nogil)
    else:
        session._libsumo.simulationStep = timed(session._libsumo.simulationStep)
    threading.Thread(target=spin, daemon=True).start()
    digest, steps = hashlib.sha256(), 0
    while session.last_time + 0.05 < 10.0:
        state = session.step()
        steps += 1
        frame = state.frame
        for column in (frame.x, frame.y, frame.speed, frame.heading, frame.leader_gap):
            digest.update(column.tobytes())
        digest.update("|".join(frame.agent_id.tolist()).encode())
    running[0] = False
    mode = session.releases_gil
    session.close()
    stamps = np.array(notes)
    # The counting thread's rate inside SUMO's steps over its rate between them (while
    # the stepping thread runs Python): both see the same share of the CPU that other
    # work leaves, so the ratio tells whether the step holds the GIL.
    starts, ends = np.array([a for a, _ in spans]), np.array([b for _, b in spans])
    inside = int((np.searchsorted(stamps, ends) - np.searchsorted(stamps, starts)).sum())
    t_inside = float((ends - starts).sum())
    window = stamps[(stamps >= starts[0]) & (stamps <= ends[-1])]
    t_all = float(ends[-1] - starts[0])
    rate_inside = inside / t_inside
    rate_between = (window.size - inside) / max(t_all - t_inside, 1e-9)
    print(json.dumps({"hash": digest.hexdigest(), "rate_ratio": rate_inside / rate_between,
                      "sumo_s": t_inside, "steps": steps, "releases_gil": mode}))
    """
)


def _stepping(swig: bool) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", STEPPING, "swig" if swig else "nogil"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.sumo
def test_the_gil_free_step_gives_the_same_frames_and_lets_other_threads_run():
    free, swig = _stepping(swig=False), _stepping(swig=True)
    assert free["releases_gil"] is True and swig["releases_gil"] is False
    assert free["steps"] == swig["steps"] == 100
    assert free["hash"] == swig["hash"]  # bit for bit the same simulation
    # Without the GIL the counting thread runs inside SUMO's steps at least about as
    # fast as between them (where it shares the GIL with the stepping thread's Python);
    # a step that held the GIL would let it in only at its edges. A ratio of rates, so
    # the CPU other work leaves the thread cancels out: 1.03-1.58 in the 12 runs whose
    # value was recorded, with both cores loaded (load average 5-10), against
    # 0.27-0.64 for the SWIG call in 11 of them. The SWIG call is not held to a bound:
    # once (of 31 loaded runs) it let the thread in at 2.3x its rate between steps.
    assert free["rate_ratio"] > 0.75, (free, swig)


@pytest.mark.sumo
@pytest.mark.parametrize("swig", [False, True])
def test_a_sumo_error_inside_a_step_fails_the_run_with_one_line(tmp_path, swig):
    out = tmp_path / "d"
    proc = risknet("run", "highway", "--duration", 10, "--out", out, "--no-progress",
                   "--no-zenoh", "--sumo-args", SUMO_FAILS_AT_3S, check=False,
                   env={"RISKNET_SWIG_STEP": "1" if swig else "0"})  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines == [
        "risknet: error: SUMO step failed: Could not build output file "
        "'/nonexistent-dir/state.xml' (No such file or directory)."
    ], proc.stderr
    run = pq.read_table(out / "runs.parquet").to_pylist()
    assert len(run) == 1 and run[0]["status"] == "failed"
    assert run[0]["error"] == "SumoError: " + lines[0].removeprefix("risknet: error: ")
    # every step before the failing one is on disk and readable, and counted
    assert run[0]["steps"] == 30 and run[0]["sim_time_s"] == pytest.approx(3.0)
    agents = read_table(out, "agents")
    assert sorted(set(agents.column("step").to_pylist())) == list(range(1, 31))
    assert agents.num_rows == run[0]["agent_steps"]


@pytest.mark.sumo
@pytest.mark.parametrize(
    "events", [(), ("--event", "hard_brake:at=3")], ids=["scored-on-the-2nd-thread", "lockstep"]
)
def test_the_second_thread_changes_no_result(tmp_path, events):
    finished_there = {}
    for name, swig in (("free", "0"), ("swig", "1")):
        proc = risknet("run", "highway", "--duration", 12, "--seed", 4, *events,
                       *param_args(HIGHWAY_400), "--out", tmp_path / name, "--no-progress",
                       "--no-zenoh", "--profile", env={"RISKNET_SWIG_STEP": swig})  # fmt: skip
        caption = re.search(r"(\d+) of (\d+) steps finished on the 2nd thread", proc.stdout)
        finished_there[name] = int(caption.group(1))
    # the e2e highway's SUMO steps (~15 ms) are far above the 2nd thread's threshold
    assert finished_there["free"] > 100 and finished_there["swig"] == 0, finished_there
    tables = {"pairs": ["step", "ego_id", "other_id"], "agents": ["step", "agent_id"],
              "events": ["event_index"]}  # fmt: skip
    for table, keys in tables.items():
        free = sorted_table(tmp_path / "free", table, keys)
        swig = sorted_table(tmp_path / "swig", table, keys)
        assert table != "pairs" or len(free) > 1000
        pd.testing.assert_frame_equal(free, swig, check_exact=True)
    if events:
        fired = read_table(tmp_path / "free", "events").to_pylist()
        assert len(fired) == 1 and fired[0]["start_time"] == pytest.approx(3.0)


# A sink that fails on its 20th step: the error must reach the run from the second thread.
FAILING_SINK = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from bridge.benchmarks.sumo import HIGHWAY_400
    from bridge.sim.run import execute_run
    from bridge.sim.spec import RunSpec

    class Failing:
        def __init__(self, ctx):
            self.steps = 0
        def write(self, state, scores):
            self.steps += 1
            if self.steps == 20:
                raise OSError("disk full (test)")
        def close(self, status):
            print("closed", status, self.steps)

    try:
        spec = RunSpec("highway", params=HIGHWAY_400, duration=10.0, out=Path(sys.argv[1]))
        execute_run(spec, sinks=[Failing])
    except OSError as exc:
        print("raised", exc)
    """
)


@pytest.mark.sumo
def test_an_error_on_the_second_thread_fails_the_run(tmp_path):
    proc = subprocess.run([sys.executable, "-c", FAILING_SINK, str(tmp_path / "d")],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    # the sink is closed once, after its failed step (no step is written after it)
    assert proc.stdout.splitlines() == ["closed failed 20", "raised disk full (test)"]
    run = pq.read_table(tmp_path / "d" / "runs.parquet").to_pylist()[0]
    assert run["status"] == "failed" and run["error"] == "OSError: disk full (test)"
    # The Parquet sink (first) wrote every step up to the failing one, and no later
    # batch: steps finished together reach the sinks together, so it may hold the
    # rest of the failing step's batch, and no step after that.
    steps = set(read_table(tmp_path / "d", "agents").column("step").to_pylist())
    assert steps == set(range(1, max(steps) + 1))
    assert 20 <= max(steps) < 20 + StepFinisher.BATCH_STEPS


def _step(k: int, agents: int = 100) -> SimpleNamespace:
    return SimpleNamespace(k=k, frame=SimpleNamespace(n=agents))


def test_the_finisher_keeps_order_and_bounds_the_queue():
    # 100 agents a step and at most 250 queued: while step k is being finished
    # (it stays queued until done), only step k + 1 can be queued beside it.
    # Step k's finishing waits until the stepping thread has tried to submit k + 2, so
    # the bound is met each time; what was done when each submit returned shows it held.
    attempted = [threading.Event() for _ in range(12)]
    done, done_when_returned = [], {}

    def finish(state, scores):
        assert attempted[state.k + 2].wait(10), "the stepping thread never ran ahead"
        done.append(state.k)

    finisher = StepFinisher(finish, background=True, max_agents=250)

    def stepping():
        for k in range(10):
            attempted[k].set()
            finisher.submit(_step(k), None, 2e-3)
            done_when_returned[k] = list(done)
        attempted[10].set()
        attempted[11].set()
        finisher.close()

    thread = threading.Thread(target=stepping)
    thread.start()
    thread.join(timeout=30)
    assert not thread.is_alive()
    assert done == list(range(10))
    # submit(k) returned only once k - 2 was done: k - 1 and k (200 agents) fill the bound
    assert all(k - 2 in done_when_returned[k] for k in range(2, 10)), done_when_returned
    assert done_when_returned[1] == []  # k = 0 and 1 fit beside each other
    # a step wider than the bound still goes (alone); inline finishing needs no thread
    inline = StepFinisher(lambda s, _: done.append(s.k), background=False)
    inline.submit(_step(99, 10**6), None, 2e-3)
    assert done[-1] == 99
    wide = StepFinisher(lambda s, _: done.append(s.k), background=True, max_agents=10)
    wide.submit(_step(100, 10**6), None, 2e-3)
    wide.close()
    assert done[-1] == 100


class _HeldStep(SimpleNamespace):
    """A step whose agent count, read a second time (when the finisher thread frees
    its queue slot after finishing or failing it), waits for ``release``."""

    def __init__(self, k: int, release: threading.Event) -> None:
        super().__init__(k=k, frame=self)
        self._reads, self._release = 0, release

    @property
    def n(self) -> int:
        self._reads += 1
        if self._reads > 1:
            self._release.wait(10)
        return 100


def test_no_step_after_a_failed_one_is_finished_queued_or_submitted_later():
    eight_queued, raised, done = threading.Event(), threading.Event(), []

    def finish(state, scores):
        if state.k == 7:
            eight_queued.wait(10)
            raise ValueError("step 7 failed")
        done.append(state.k)

    finisher = StepFinisher(finish, background=True)
    for k in range(9):  # step 7 is held until step 8 is queued behind it
        finisher.submit(_HeldStep(k, raised) if k == 7 else _step(k), None, 2e-3)
    eight_queued.set()
    assert finisher.failed.wait(10)
    # The finisher thread has recorded the failure and is held before it takes up
    # step 8; the stepping thread raises the error now, then lets it go on. (The
    # failure used to be forgotten once raised, and step 8 was finished.)
    with pytest.raises(ValueError, match="step 7 failed"):
        finisher.submit(_step(9), None, 2e-3)
    raised.set()
    finisher.close()  # already raised: close does not raise it again
    assert done == [0, 1, 2, 3, 4, 5, 6]
    with pytest.raises(ValueError, match="step 7 failed"):  # nor is any later step
        finisher.submit(_step(10), None, 2e-3)
    assert done == [0, 1, 2, 3, 4, 5, 6]
    # close raises an error that no submit has raised yet
    late = StepFinisher(lambda s, _: (_ for _ in ()).throw(ValueError("late")), background=True)
    late.submit(_step(0), None, 2e-3)
    with pytest.raises(ValueError, match="late"):
        late.close()


def test_an_inline_failure_stops_every_later_step():
    done = []

    def finish(state, scores):
        if state.k == 1:
            raise ValueError("step 1 failed")
        done.append(state.k)

    finisher = StepFinisher(finish, background=False)
    finisher.submit(_step(0), None, 0.0)
    for k in (1, 2):
        with pytest.raises(ValueError, match="step 1 failed"):
            finisher.submit(_step(k), None, 0.0)
    finisher.close()
    assert done == [0]


def test_the_finisher_goes_inline_while_sumo_steps_are_short_and_keeps_the_order():
    where = []

    def finish(state, scores):
        where.append((state.k, threading.current_thread() is threading.main_thread()))

    finisher = StepFinisher(finish, background=True)
    # smoothed SUMO step CPU time: long steps (background), short ones (inline), long again
    times = [5e-3] * 10 + [0.1e-3] * 40 + [5e-3] * 40
    for k, sumo_s in enumerate(times):
        finisher.submit(SimpleNamespace(k=k, frame=SimpleNamespace(n=10)), None, sumo_s)
    finisher.close()
    assert [k for k, _ in where] == list(range(len(times)))  # in order across the switches
    inline = [k for k, on_main in where if on_main]
    # Smoothing 0.9 / 0.1 from 5 ms: below 0.5 ms after n short steps when
    # 0.1 + 4.9 * 0.9**n < 0.5, n = 24 (step 33); back above 1 ms after m long ones
    # when 5 - (5 - 0.172) * 0.9**m > 1, m = 2 (step 51, so 50 is the last inline).
    assert inline == list(range(33, 51)), inline
    assert finisher.background_steps == len(times) - len(inline)


def test_an_error_met_while_switching_to_inline_stops_the_step_that_triggered_it():
    done, one_queued = [], threading.Event()

    def finish(state, scores):
        one_queued.wait(10)  # step 0 is held until step 1 is queued behind it
        if state.k == 1:
            raise ValueError("step 1 failed")
        done.append(state.k)

    finisher = StepFinisher(finish, background=True)
    # smoothed: 0.6 ms (background), 0.54, then 0.486 < 0.5 ms: step 2 switches to inline
    finisher.submit(_step(0), None, 0.6e-3)
    finisher.submit(_step(1), None, 0.0)
    one_queued.set()
    with pytest.raises(ValueError, match="step 1 failed"):
        finisher.submit(_step(2), None, 0.0)  # waits for 0 and 1 first, then raises
    finisher.close()
    assert done == [0]  # step 2 was not finished after the failure
