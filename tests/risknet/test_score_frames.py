"""Several steps scored in one call: the same pairs and values as each step alone."""

from __future__ import annotations

import numpy as np
import pytest

from risknet.config import EngineConfig
from risknet.engine import score_frame, score_frames
from risknet.field import FieldParams
from risknet.frame import AgentKind, Frame, ScoredSteps


def _frame(rng, step: int, n: int, leaders: bool) -> Frame:
    """A junction's worth of road users (all kinds, some standing), within 60 m, so
    that nearly every pair interacts; with or without leaders given."""
    ids = [f"v{k}" for k in rng.permutation(n + 3)[:n]]  # ids move between rows
    leader_id = [ids[k - 1] if k and rng.random() < 0.6 else "" for k in range(n)]
    for k in np.flatnonzero(rng.random(n) < 0.15):  # a leader out of view: maybe in
        leader_id[k] = f"v{rng.integers(0, 40)}"  # another step, maybe in none
    return Frame.from_kinematics(
        step=step,
        time=0.1 * step,
        agent_id=ids,
        kind=rng.integers(0, len(AgentKind), n).astype(np.int8),
        x=rng.uniform(-30, 30, n),
        y=rng.uniform(-30, 30, n),
        heading=rng.uniform(-np.pi, np.pi, n),
        speed=np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0, 15, n)),
        length=rng.choice([0.5, 1.8, 4.5, 12.0], n),
        width=rng.choice([0.5, 0.7, 1.8, 2.5], n),
        lane=[f"e{k % 3}_0" if rng.random() < 0.8 else "" for k in range(n)],
        lane_pos=rng.uniform(0, 100, n),
        speed_limit=np.where(rng.random(n) < 0.5, 13.9, np.nan),
        leader_id=leader_id if leaders else None,
        leader_gap=rng.uniform(1, 40, n) if leaders else None,
    )


def _assert_same(batch: ScoredSteps, alone: list) -> None:
    assert len(batch) == len(alone)
    for k, expected in enumerate(alone):
        got = batch.step_scores(k)
        assert got.frame is expected.frame
        np.testing.assert_array_equal(got.pairs.i, expected.pairs.i)
        np.testing.assert_array_equal(got.pairs.j, expected.pairs.j)
        assert got.measures.keys() == expected.measures.keys()
        for name, values in expected.measures.items():
            # bit for bit: the same kernels on the same inputs
            np.testing.assert_array_equal(got.measures[name], values, err_msg=name)


@pytest.mark.parametrize("lane_factor", [1.0, 0.5])
def test_a_batch_scores_each_step_as_if_alone(lane_factor):
    rng = np.random.default_rng(21)
    config = EngineConfig(field=FieldParams(lane_boundary_factor=lane_factor))
    # empty steps, single agents, steps with and without leaders (the lane fallback);
    # one step too large for the grid's every-pair test (risknet.fast.SMALL_GROUP)
    sizes = [12, 0, 1, 30, 2, 17, 0, 25, 90, 6]
    frames = [_frame(rng, s, n, leaders=s % 3 != 1) for s, n in enumerate(sizes)]
    alone = [score_frame(f, config) for f in frames]
    assert sum(s.pairs.size for s in alone) > 1000
    batch = score_frames(frames, config)
    _assert_same(batch, alone)
    assert batch.pair_bounds[-1] == batch.scores.pairs.size
    np.testing.assert_array_equal(np.diff(batch.agent_bounds), sizes)
    # each row's step and time, as the sinks write them
    steps = batch.per_row(batch.steps, "pairs")
    expected = np.repeat(np.arange(len(sizes)), [s.pairs.size for s in alone])
    np.testing.assert_array_equal(steps, expected)


def test_agents_in_different_steps_never_pair():
    """The same agents standing at the same place in two steps: pairs only within each."""
    rng = np.random.default_rng(3)
    first = _frame(rng, 0, 20, leaders=True)
    import dataclasses

    second = dataclasses.replace(first, step=1, time=0.1)
    batch = score_frames([first, second])
    pairs, bounds = batch.scores.pairs, batch.agent_bounds
    same_step = (pairs.i < bounds[1]) == (pairs.j < bounds[1])
    assert same_step.all()
    assert batch.pair_bounds[1] * 2 == pairs.size  # both steps alike


def test_one_frame_is_its_own_scores():
    rng = np.random.default_rng(5)
    frame = _frame(rng, 0, 9, leaders=True)
    batch = score_frames([frame])
    assert batch.scores.frame is frame and batch.step_scores(0) is batch.scores
    _assert_same(batch, [score_frame(frame)])


@pytest.mark.sumo
def test_frames_of_a_real_junction(tmp_path):
    """A SUMO intersection with pedestrians and cyclists, 20 s, in batches of 1 to 32."""
    import sumo_scenarios
    from bridge.sim.session import SumoSession, build_sumo_command

    params = sumo_scenarios.resolve_params("intersection", {})
    built = sumo_scenarios.build("intersection", params, 2, 20.0, tmp_path)
    session = SumoSession(
        build_sumo_command(
            net_file=str(built.net_file),
            route_files=tuple(map(str, built.route_files)),
            additional_files=tuple(map(str, built.additional_files)),
            scenario_options=tuple(built.sumo_options),
            step_length=0.1,
            seed=2,
            duration=20.0,
        ),
        log_path=tmp_path / "sumo.log",
    )
    session.start()
    try:
        frames = [session.step().frame for _ in range(200)]
    finally:
        session.close()
    kinds = set(np.concatenate([f.kind for f in frames]).tolist())
    assert {AgentKind.PEDESTRIAN, AgentKind.BICYCLE} <= kinds
    alone = [score_frame(f) for f in frames]
    start = 0
    for size in (1, 3, 32, 7, 64, 93):
        _assert_same(score_frames(frames[start : start + size]), alone[start : start + size])
        start += size
    assert start == len(frames)
