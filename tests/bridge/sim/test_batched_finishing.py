"""Steps finished several at a time: how the finisher groups them, and that a run's
results do not depend on it."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import pandas as pd
import pytest
from helpers import sorted_table

from bridge.sim import finisher as finisher_module
from bridge.sim.finisher import StepFinisher

SHORT = 0.1e-3  # [s] a SUMO step's CPU time that keeps the finisher inline
LONG = 5e-3  # one that keeps it in the background


def _step(k: int, agents: int = 10) -> SimpleNamespace:
    return SimpleNamespace(k=k, frame=SimpleNamespace(n=agents))


class _Clock:
    """The finisher's wall clock, moved by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch):
    fake = _Clock()
    monkeypatch.setattr(finisher_module, "wallclock", fake)
    return fake


def _recording():
    calls = []

    def one(state, scores):
        calls.append([state.k])

    def many(states):
        calls.append([s.k for s in states])

    return calls, one, many


def test_inline_steps_wait_for_a_full_batch_many_agents_or_a_short_time(clock):
    calls, one, many = _recording()
    finisher = StepFinisher(one, background=False, finish_many=many)
    batch = StepFinisher.BATCH_STEPS
    for k in range(2 * batch + 6):
        finisher.submit(_step(k), None, SHORT)
    assert calls == [list(range(batch)), list(range(batch, 2 * batch))]  # BATCH_STEPS each
    finisher.close()  # the rest, at the end
    assert calls[-1] == list(range(2 * batch, 2 * batch + 6))
    calls.clear()
    for k in range(4):  # 600 agents a step: BATCH_AGENTS (2,048) after four
        finisher.submit(_step(k, 600), None, SHORT)
    assert calls == [[0, 1, 2, 3]]
    finisher.close()
    calls.clear()
    finisher.submit(_step(0), None, SHORT)
    finisher.submit(_step(1), None, SHORT)
    clock.now += StepFinisher.BATCH_WAIT_S  # the first has waited long enough
    finisher.submit(_step(2), None, SHORT)
    assert calls == [[0, 1, 2]]
    clock.now += 1.0  # a step alone goes through the one-step path
    finisher.submit(_step(3), None, SHORT)
    finisher.close()
    assert calls == [[0, 1, 2], [3]]


def test_held_steps_go_before_the_finisher_turns_to_the_background(clock):
    order, last = [], threading.Event()

    def one(state, scores):
        many([state])

    def many(states):
        order.extend(s.k for s in states)
        if states[-1].k == 12:
            last.set()

    finisher = StepFinisher(one, background=True, finish_many=many)
    finisher._inline, finisher._sumo_cpu_s = True, SHORT  # as after a run of short steps
    for k in range(5):
        finisher.submit(_step(k), None, SHORT)
    assert order == []  # held
    for k in range(5, 13):  # long steps: the smoothed time passes 1 ms at step 5
        finisher.submit(_step(k), None, 0.1)
    assert last.wait(30)
    finisher.close()
    assert order == list(range(13))
    assert finisher.background_steps == 8  # steps 5 to 12


def test_the_second_thread_takes_the_queued_steps_together():
    started, release, calls = threading.Event(), threading.Event(), []

    def one(state, scores):
        if state.k == 0:
            started.set()
            release.wait(30)  # step 0 holds the thread until 40 more are queued
        calls.append([state.k])

    def many(states):
        calls.append([s.k for s in states])

    finisher = StepFinisher(one, background=True, finish_many=many)
    batch = StepFinisher.BATCH_STEPS
    finisher.submit(_step(0), None, LONG)
    assert started.wait(30)
    for k in range(1, batch + 9):
        finisher.submit(_step(k), None, LONG)
    release.set()
    finisher.close()
    assert calls[:2] == [[0], list(range(1, batch + 1))]  # BATCH_STEPS at most
    assert [k for call in calls for k in call] == list(range(batch + 9))


def test_a_failed_batch_stops_every_later_step(clock):
    calls, one, _ = _recording()

    def many(states):
        raise ValueError("disk full (test)")

    finisher = StepFinisher(one, background=False, finish_many=many)
    batch = StepFinisher.BATCH_STEPS
    with pytest.raises(ValueError, match="disk full"):
        for k in range(batch + 8):
            finisher.submit(_step(k), None, SHORT)
    assert k == batch - 1  # raised on the step that filled the batch
    with pytest.raises(ValueError, match="disk full"):
        finisher.submit(_step(batch + 8), None, SHORT)
    finisher.close()  # raised already
    assert calls == []


@pytest.mark.sumo
def test_a_run_writes_the_same_whether_its_steps_are_finished_together_or_alone(
    tmp_path, monkeypatch
):
    """The default intersection (pedestrians, cyclists, signals), 40 s, in one process:
    batches of up to BATCH_STEPS steps against one step at a time."""
    from bridge.sim import run as run_module
    from bridge.sim.run import execute_run
    from bridge.sim.spec import RunSpec

    sizes = []
    score_frames = run_module.score_frames

    def counted(frames, config):
        sizes.append(len(frames))
        return score_frames(frames, config)

    monkeypatch.setattr(run_module, "score_frames", counted)
    summaries = {}
    for name, batch in (("together", StepFinisher.BATCH_STEPS), ("alone", 1)):
        monkeypatch.setattr(StepFinisher, "BATCH_STEPS", batch)
        spec = RunSpec("intersection", seed=5, duration=40.0, out=tmp_path / name)
        summaries[name] = execute_run(spec)
        assert summaries[name].status == "completed"
        if name == "together":
            assert max(sizes) > 8 and sum(sizes) > 200, sizes  # batched for the most part
            sizes.clear()
    assert sizes == []  # one at a time: no batch
    together, alone = summaries["together"], summaries["alone"]
    assert together.top_pairs == alone.top_pairs
    assert (together.steps, together.pairs_scored, together.agent_steps) == (
        alone.steps,
        alone.pairs_scored,
        alone.agent_steps,
    )
    tables = {"pairs": ["step", "ego_id", "other_id"], "agents": ["step", "agent_id"],
              "encounters": ["agent_a", "agent_b", "start_time"]}  # fmt: skip
    for table, keys in tables.items():
        a = sorted_table(tmp_path / "together", table, keys)
        b = sorted_table(tmp_path / "alone", table, keys)
        assert len(a) > {"pairs": 50_000, "agents": 5_000, "encounters": 100}[table], table
        pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_the_second_thread_waits_for_a_batch_but_not_for_ever(monkeypatch):
    """In the background a batch fills up before it is finished (BATCH_STEPS here:
    the wait is made longer than the test), while a lone step goes once it has waited
    BATCH_WAIT_S, and a switch to inline or the close does not wait at all."""
    calls, done = [], threading.Event()

    def one(state, scores):
        calls.append([state.k])
        done.set()

    def many(states):
        calls.append([s.k for s in states])
        done.set()

    monkeypatch.setattr(StepFinisher, "BATCH_WAIT_S", 1e6)
    finisher = StepFinisher(one, background=True, finish_many=many)
    for k in range(StepFinisher.BATCH_STEPS + 3):
        finisher.submit(_step(k), None, LONG)
    assert done.wait(30)
    assert calls == [list(range(StepFinisher.BATCH_STEPS))]  # not one at a time
    # The three left wait for more; a run of short steps turns the finisher inline
    # (after ~20 of them, as the smoothed step time falls), which drains the queue:
    # the second thread takes what is queued at once.
    switched = threading.Thread(
        target=lambda: [finisher.submit(_step(100 + k), None, SHORT) for k in range(40)]
    )
    switched.start()
    switched.join(30)
    assert not switched.is_alive(), "the switch to inline waited for a batch to fill"
    assert not finisher._queue and finisher._inline
    finisher.close()
    assert [k for call in calls for k in call] == [
        *range(StepFinisher.BATCH_STEPS + 3),
        *range(100, 140),
    ]

    monkeypatch.setattr(StepFinisher, "BATCH_WAIT_S", 0.05)
    calls.clear()
    done.clear()
    finisher = StepFinisher(one, background=True, finish_many=many)
    finisher.submit(_step(0), None, LONG)
    assert done.wait(30)  # alone, once it had waited
    assert calls == [[0]]
    finisher.close()
