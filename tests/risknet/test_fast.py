"""The compiled fast path equals the numpy reference within float32 tolerance."""

import numpy as np
import pytest

from risknet.config import EngineConfig, with_overrides
from risknet.engine import score_frame
from risknet.frame import Frame


def random_frame(seed, n=400, with_leaders=False):
    rng = np.random.default_rng(seed)
    kind = rng.integers(0, 6, n).astype(np.int8)
    lane = rng.choice(["a", "b", "c", ""], n)
    frame = Frame.from_kinematics(
        step=0,
        time=0.0,
        agent_id=[f"a{k}" for k in range(n)],
        kind=kind,
        x=rng.uniform(0, 300, n),
        y=rng.uniform(0, 30, n),
        heading=rng.uniform(-np.pi, np.pi, n),
        speed=rng.uniform(0, 35, n),
        length=rng.uniform(0.3, 15, n),
        width=rng.uniform(0.3, 2.6, n),
        lane=lane,
        lane_pos=rng.uniform(0, 300, n),
        speed_limit=rng.choice([np.nan, 13.9, 33.3], n),
        leader_id=rng.choice([f"a{k}" for k in range(n)] + [""] * n, n) if with_leaders else None,
        leader_gap=rng.uniform(-1, 80, n) if with_leaders else None,
    )
    frame.validate()
    return frame


def assert_close(fast, ref, name):
    fast = fast.astype(np.float64)
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(ref), err_msg=name)
    np.testing.assert_array_equal(np.isposinf(fast), np.isposinf(ref), err_msg=name)
    finite = np.isfinite(ref)
    np.testing.assert_allclose(fast[finite], ref[finite], rtol=2e-6, atol=1e-5, err_msg=name)


VARIANT = ["field.angle=velocity", "field.lane_boundary_factor=0.5", "field.speeding_gain=2.0",
           "rss.response_time_s=0.4"]  # fmt: skip


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("overrides", [[], VARIANT])
def test_fast_equals_reference(seed, overrides):
    config = with_overrides(EngineConfig(), overrides)
    frame = random_frame(seed, with_leaders=seed == 2)
    fast = score_frame(frame, config)
    ref = score_frame(frame, config, reference=True)
    assert fast.pairs.size > 1000
    assert fast.measures.keys() == ref.measures.keys()
    for name in ref.measures:
        assert fast[name].dtype == np.float32
        assert_close(fast[name], ref[name], name)
    # The checks would notice a difference: the fixture has follower pairs,
    # 2-D conflicts and DRF hits.
    assert np.isfinite(ref["ttc"]).any() and np.isfinite(ref["ttc_2d"]).any()
    assert (ref["drf"] > 0).any()


def test_single_measure_kernels_equal_reference():
    """Measures computed one by one (not fused) take the per-measure kernels."""
    frame = random_frame(4, with_leaders=True)
    for name in ("field", "lane", "ttc_2d", "rss", "drf"):
        fast = score_frame(frame, measures=[name])
        ref = score_frame(frame, measures=[name], reference=True)
        assert fast.measures.keys() == ref.measures.keys()
        for column in ref.measures:
            assert_close(fast[column], ref[column], column)
