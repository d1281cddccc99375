"""The run summary's top pairs against a brute-force ranking of every step's pairs."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import batch_of, make_frame

from bridge.sim.run import _TopPairs
from risknet.frame import PairIndex, PairScores


def _steps(n_steps=60, n_agents=7, seed=4):
    rng = np.random.default_rng(seed)
    ids = [f"a{k}" for k in range(n_agents)]
    i, j = np.nonzero(~np.eye(n_agents, dtype=bool))
    pairs = PairIndex(i.astype(np.int32), j.astype(np.int32))
    for step in range(n_steps):
        agents = [
            {"id": a, "x": float(rng.uniform(0, 50)), "y": float(rng.uniform(0, 5)),
             "speed": float(rng.uniform(0, 20))}
            for a in ids
        ]  # fmt: skip
        frame = make_frame(agents, step=step, time=0.1 * step)
        field = rng.exponential(100.0, size=i.size).astype(np.float32)
        field[rng.random(i.size) < 0.1] = np.nan  # undefined for some pairs
        measures = {"field": field, "distance": rng.uniform(1, 50, i.size).astype(np.float32)}
        yield PairScores(frame=frame, pairs=pairs, measures=measures)


def test_top_pairs_equal_a_brute_force_ranking():
    top = _TopPairs("field", keep=10)
    best: dict[tuple[str, str], float] = {}
    for scores in _steps():
        top.update(scores)
        ids = scores.frame.agent_id
        for k, value in enumerate(scores.measures["field"]):
            if np.isnan(value):
                continue
            a, b = str(ids[scores.pairs.i[k]]), str(ids[scores.pairs.j[k]])
            key = (min(a, b), max(a, b))
            best[key] = max(best.get(key, -np.inf), float(value))
    expected = sorted(best.items(), key=lambda kv: -kv[1])[:10]
    got = top.result()
    assert [t.value for t in got] == [v for _, v in expected]
    assert [tuple(sorted((t.ego_id, t.other_id))) for t in got] == [k for k, _ in expected]


@pytest.mark.parametrize("sizes", [(1,) * 60, (60,), (7, 1, 30, 2, 20)])
def test_steps_handed_over_together_rank_as_one_at_a_time(sizes):
    steps = list(_steps(seed=9))
    # ties: the same value for another pair at another step, and for one pair twice
    steps[40].measures["field"][3] = steps[10].measures["field"][5] = 2000.0
    steps[41].measures["field"][5] = 2000.0
    one = _TopPairs("field", keep=10)
    for scores in steps:
        one.update(scores)
    together, start = _TopPairs("field", keep=10), 0
    for size in sizes:
        together.update_steps(batch_of(steps[start : start + size]))
        start += size
    assert start == len(steps)
    assert together.result() == one.result()
    assert sum(t.value == 2000.0 for t in one.result()) == 2
