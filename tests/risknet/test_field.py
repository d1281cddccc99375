"""Hand-computed fixtures for the RiskNet field, eq. (2)-(11).

Every expected number below is worked out in the comment beside it: two cars
of 1500 kg have a reduced mass of 750 kg; v0 = 100 m/s, beta = 1, k = 1,
no speed limit (C = 1) unless a test says otherwise.
"""

import math

import numpy as np
import pytest

from risknet.config import EngineConfig
from risknet.engine import score_frame
from risknet.field import FieldParams, interaction_field
from risknet.frame import AgentKind, PairIndex


def both_orders():
    return PairIndex(np.array([0, 1], dtype=np.int32), np.array([1, 0], dtype=np.int32))


def test_following_car_ahead_weighs_more_than_behind(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=30.0),
            dict(id="lead", x=20.0, y=0.0, heading=0.0, speed=20.0),
        ]
    )
    out = interaction_field(frame, both_orders())
    # E = 0.5 * 750 * (30 - 20)^2 = 37500 J for both orders.
    assert out["energy"] == pytest.approx([37500.0, 37500.0])
    # ego -> lead: bearing 0, alpha_lon = (100 + 30) / (100 - 20) = 1.625,
    # F = 1.625 * 37500 / 20 = 3046.875 N.
    # lead -> ego: bearing pi, alpha_lon = (100 - 20) / (100 + 30) = 8/13,
    # F = 8/13 * 37500 / 20 = 1153.846... N.
    assert out["alpha_lon"] == pytest.approx([1.625, 80.0 / 130.0])
    assert out["alpha_lat"] == pytest.approx([1.0, 1.0])
    assert out["distance"] == pytest.approx([20.0, 20.0])
    assert out["field"] == pytest.approx([3046.875, 80.0 / 130.0 * 37500.0 / 20.0])


def test_velocity_angle_convention_ignores_who_is_ahead(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=30.0),
            dict(id="lead", x=20.0, y=0.0, heading=0.0, speed=20.0),
        ]
    )
    out = interaction_field(frame, both_orders(), FieldParams(angle="velocity"))
    # theta = 0 for both orders: (100 + 30)/(100 - 20) and (100 + 20)/(100 - 30).
    assert out["alpha_lon"] == pytest.approx([1.625, 120.0 / 70.0])


def test_head_on(frame_factory):
    frame = frame_factory(
        [
            dict(id="a", x=0.0, y=0.0, heading=0.0, speed=20.0),
            dict(id="b", x=50.0, y=0.0, heading=math.pi, speed=20.0),
        ]
    )
    out = interaction_field(frame, both_orders())
    # |dv| = 40 m/s, E = 0.5 * 750 * 1600 = 600000 J; each sees the other
    # dead ahead: alpha_lon = 120 / 80 = 1.5; F = 1.5 * 600000 / 50 = 18000 N.
    assert out["energy"] == pytest.approx([600000.0, 600000.0])
    assert out["field"] == pytest.approx([18000.0, 18000.0])


def test_lateral_neighbour_is_attenuated(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=10.0),
            dict(id="left", x=0.0, y=3.5, heading=0.0, speed=15.0),
        ]
    )
    out = interaction_field(frame, both_orders())
    # bearing +-90 deg: cos = 0 so alpha_lon = 1, alpha_lat = exp(-1);
    # E = 0.5 * 750 * 25 = 9375 J; F = exp(-1) * 9375 / 3.5 = 985.391 N.
    assert out["alpha_lon"] == pytest.approx([1.0, 1.0])
    assert out["alpha_lat"] == pytest.approx([math.exp(-1.0)] * 2)
    assert out["field"] == pytest.approx([985.3914] * 2, rel=1e-6)


def test_truck_mass_and_kind_weight(frame_factory):
    frame = frame_factory(
        [
            dict(id="car", x=0.0, y=0.0, heading=0.0, speed=25.0),
            dict(id="truck", kind=AgentKind.TRUCK, x=30.0, y=0.0, heading=0.0, speed=20.0),
        ]
    )
    params = FieldParams(k_by_kind={"truck": 0.5})
    out = interaction_field(frame, both_orders(), params)
    # reduced mass 1500 * 15000 / 16500 = 1363.64 kg; |dv|^2 = 25;
    # car -> truck: k = 0.5, E = 0.5 * 0.5 * 1363.64 * 25 = 8522.73 J;
    # truck -> car: k = 1 (car), E = 17045.45 J.
    mu = 1500.0 * 15000.0 / 16500.0
    assert out["energy"] == pytest.approx([0.25 * mu * 25.0, 0.5 * mu * 25.0])


def test_equal_velocities_give_zero_however_close(frame_factory):
    frame = frame_factory(
        [
            dict(id="a", x=0.0, y=0.0, heading=0.0, speed=30.0),
            dict(id="b", x=5.0, y=0.0, heading=0.0, speed=30.0),
        ]
    )
    out = interaction_field(frame, both_orders())
    assert np.all(out["energy"] == 0.0)
    assert np.all(out["field"] == 0.0)


def test_overlapping_agents_stay_finite(frame_factory):
    frame = frame_factory(
        [
            dict(id="a", x=0.0, y=0.0, heading=0.0, speed=10.0),
            dict(id="b", x=0.0, y=0.0, heading=0.0, speed=0.0),
        ]
    )
    out = interaction_field(frame, both_orders())
    # r = 0 -> divisor min_distance_m = 1 m; theta = atan2(0, 0) - 0 = 0;
    # a -> b: alpha_lon = (100 + 10)/(100 - 0) = 1.1, E = 37500, F = 41250 N.
    assert np.all(np.isfinite(out["field"]))
    assert out["distance"] == pytest.approx([0.0, 0.0])
    assert out["field"][0] == pytest.approx(41250.0)
    scores = score_frame(frame)
    assert np.all(np.isfinite(scores.ego_totals()))


def test_speeding_raises_environment_factor(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=10.0, speed_limit=15.0),
            dict(id="fast", x=-20.0, y=0.0, heading=0.0, speed=30.0, speed_limit=15.0),
        ]
    )
    out = interaction_field(frame, both_orders())
    # C for ego -> fast: 1 + (30/15 - 1) = 2; for fast -> ego: ego is under its limit, C = 1.
    # E = C * 0.5 * 750 * 400.
    assert out["energy"] == pytest.approx([2 * 150000.0, 150000.0])


def test_faster_than_wave_speed_gives_zero_weight(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=10.0),
            dict(id="rocket", x=30.0, y=0.0, heading=0.0, speed=60.0),
        ]
    )
    out = interaction_field(frame, both_orders(), FieldParams(wave_speed_mps=50.0))
    # denominator 50 - 60 < 0: the max(0, .) of eq. (8) gives 0, not a negative weight.
    assert out["alpha_lon"][0] == 0.0
    assert out["field"][0] == 0.0


def test_ego_totals_sum_over_others(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=30.0),
            dict(id="lead", x=20.0, y=0.0, heading=0.0, speed=20.0),
            dict(id="left", x=0.0, y=3.5, heading=0.0, speed=35.0),
        ]
    )
    scores = score_frame(frame, EngineConfig())
    totals = scores.ego_totals()
    mask = scores.pairs.i == 0
    assert totals[0] == pytest.approx(scores["field"][mask].sum())
    # ego -> lead is 3046.875 N (see the following test); ego -> left:
    # E = 0.5 * 750 * 25, alpha = exp(-1), r = 3.5.
    assert totals[0] == pytest.approx(3046.875 + 9375.0 * math.exp(-1.0) / 3.5)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(beta=-1.0),
        dict(angle="sideways"),
        dict(k_by_kind={"tank": 1.0}),
        dict(k_by_kind={"car": 2.0}),
        dict(wave_speed_mps=0.0),
        dict(min_distance_m=0.0),
    ],
)
def test_bad_field_params_are_refused(kwargs):
    with pytest.raises(ValueError):
        FieldParams(**kwargs)


def test_ego_totals_compiled_are_bincounts_sums_bit_for_bit():
    """The compiled per-ego sums (scored pairs: int32 egos, float32 values) add the
    finite values in pair order, as numpy's bincount does; NaN and inf count as 0."""
    from risknet.frame import Frame, PairScores

    rng = np.random.default_rng(12)
    n, p = 50, 4000
    frame = Frame.from_kinematics(
        step=0, time=0.0, agent_id=[f"a{k}" for k in range(n)], kind=np.zeros(n),
        x=np.arange(n, dtype=float), y=np.zeros(n), heading=np.zeros(n), speed=np.zeros(n),
        length=np.ones(n), width=np.ones(n),
    )  # fmt: skip
    values = (rng.standard_normal(p) * 10.0 ** rng.uniform(-3, 6, p)).astype(np.float32)
    values[::9], values[::31], values[::37] = np.nan, np.inf, -np.inf
    for egos in (np.sort(rng.integers(0, n - 1, p)), rng.integers(0, n - 1, p)):  # sorted or not
        pairs = PairIndex(egos.astype(np.int32), np.full(p, n - 1, np.int32))
        got = PairScores(frame, pairs, {"field": values}).ego_totals()
        finite = np.where(np.isfinite(values), values, 0.0)
        want = np.bincount(egos, weights=finite, minlength=n)
        assert got.dtype == np.float64 and got.shape == (n,)
        assert np.array_equal(got.view(np.int64), want.view(np.int64))
        assert got[n - 1] == 0.0  # an agent that is no pair's ego
