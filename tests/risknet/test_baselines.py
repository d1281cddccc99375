"""Hand-computed fixtures for the baseline measures (TTC, THW, DRAC, 2-D TTC, RSS, DRF)."""

import math

import numpy as np
import pytest

from risknet.baselines.drf import DRFParams, field_height
from risknet.config import EngineConfig
from risknet.engine import score_frame
from risknet.frame import AgentKind, Frame, PairIndex
from risknet.leaders import leaders
from risknet.measures import (
    ALL_MEASURES,
    COLUMNS,
    FORECAST_COLUMNS,
    MEASURES,
    Column,
    Measure,
    register,
)


def pair_scores(frame, config=None):
    pairs = PairIndex(np.array([0, 1], dtype=np.int32), np.array([1, 0], dtype=np.int32))
    return score_frame(frame, config or EngineConfig(), pairs=pairs).measures


def following(follower_speed=15.0, leader_speed=10.0, **extra):
    # Car centres 20 m apart on lane L0, both 4.5 m long; lane_pos is the
    # front bumper: 100 + 2.25 and 120 + 2.25. Bumper gap = 20 - 4.5 = 15.5 m.
    return Frame.from_kinematics(
        step=0,
        time=0.0,
        agent_id=["f", "l"],
        kind=[0, 0],
        x=[0.0, 20.0],
        y=[0.0, 0.0],
        heading=[0.0, 0.0],
        speed=[follower_speed, leader_speed],
        length=[4.5, 4.5],
        width=[1.8, 1.8],
        lane=["L0", "L0"],
        lane_pos=[102.25, 122.25],
        **extra,
    )


def test_follower_closing_at_5_mps_on_a_leader_20_m_ahead():
    m = pair_scores(following())
    # TTC = 20 m / 5 m/s = 4 s minus the lengths: (20 - 4.5) / 5 = 3.1 s, in both orders.
    assert m["ttc"] == pytest.approx([3.1, 3.1], abs=1e-12)
    # 2-D TTC of the aligned boxes: the follower's front (x = 2.25) meets the
    # leader's rear (x = 17.75) after 15.5 / 5 = 3.1 s.
    assert m["ttc_2d"] == pytest.approx([3.1, 3.1], abs=1e-12)
    # THW = 15.5 / 15; DRAC = 5^2 / (2 * 15.5).
    assert m["thw"] == pytest.approx([15.5 / 15.0] * 2)
    assert m["drac"] == pytest.approx([25.0 / 31.0] * 2)


def test_leader_given_by_the_frame_wins_over_lane_order():
    frame = following(leader_id=["l", ""], leader_gap=[12.0, np.nan])
    m = pair_scores(frame)
    assert m["ttc"] == pytest.approx([12.0 / 5.0] * 2)
    lead = leaders(frame)
    assert lead.index.tolist() == [1, -1]


@pytest.mark.parametrize("follower_speed", [15.0, 5.0])  # closing, and falling back
@pytest.mark.parametrize("reference", [True, False])
def test_a_leader_whose_gap_is_unknown_gets_no_lane_measure(follower_speed, reference):
    # a client's frame may name the leader without its gap: TTC, THW and DRAC are
    # unknown, not infinite (an inf DRAC would fire a `drac>3` alert with no data)
    frame = following(follower_speed=follower_speed, leader_id=["l", ""],
                      leader_gap=[np.nan, np.nan])  # fmt: skip
    pairs = PairIndex(np.array([0, 1], dtype=np.int32), np.array([1, 0], dtype=np.int32))
    m = score_frame(frame, EngineConfig(), pairs=pairs, reference=reference).measures
    for name in ("ttc", "thw", "drac"):
        assert np.isnan(m[name]).all(), (name, m[name])


def test_pair_that_never_meets():
    m = pair_scores(following(follower_speed=10.0, leader_speed=15.0))
    assert np.all(np.isinf(m["ttc"])) and np.all(m["ttc"] > 0)
    assert np.all(np.isinf(m["ttc_2d"]))
    assert m["drac"] == pytest.approx([0.0, 0.0])


def test_pairs_that_are_not_followers_get_nan_lane_measures(frame_factory):
    frame = frame_factory(
        [
            dict(id="a", x=0.0, y=0.0, heading=0.0, speed=20.0, lane="L0"),
            dict(id="b", x=10.0, y=3.5, heading=0.0, speed=10.0, lane="L1"),
        ]
    )
    m = pair_scores(frame)
    assert np.all(np.isnan(m["ttc"])) and np.all(np.isnan(m["thw"]))
    assert np.all(np.isnan(m["drac"]))
    # side by side, 3.5 m apart and parallel: the boxes (1.8 m wide) never touch
    assert np.all(np.isposinf(m["ttc_2d"]))


def test_overlapping_boxes_have_zero_ttc_2d(frame_factory):
    frame = frame_factory(
        [
            dict(id="a", x=0.0, y=0.0, heading=0.0, speed=10.0),
            dict(id="b", x=3.0, y=0.5, heading=0.3, speed=0.0),
        ]
    )
    assert pair_scores(frame)["ttc_2d"] == pytest.approx([0.0, 0.0])


def test_perpendicular_crossing(frame_factory):
    # A: 4 x 2 m heading east at 10 m/s from (0, 0): front edge at x = 2 + 10 t,
    # y in [-1, 1]. B: 4 x 2 m heading north at 10 m/s from (20.5, -20): left
    # edge x = 19.5, front at y = -18 + 10 t. A's front reaches B's left edge at
    # t = (19.5 - 2) / 10 = 1.75 s, when B spans y in [-4.5, -0.5] and so
    # overlaps A's y span: first contact at 1.75 s (B's front reached y = -1
    # at 1.7 s, while A was still left of x = 19.5).
    frame = frame_factory(
        [
            dict(id="a", x=0.0, y=0.0, heading=0.0, speed=10.0, length=4.0, width=2.0),
            dict(id="b", x=20.5, y=-20.0, heading=math.pi / 2, speed=10.0, length=4.0, width=2.0),
        ]
    )
    assert pair_scores(frame)["ttc_2d"] == pytest.approx([1.75, 1.75], abs=1e-9)


def test_rss_longitudinal_same_direction_worked_example(frame_factory):
    frame = frame_factory(
        [
            dict(id="rear", x=0.0, y=0.0, heading=0.0, speed=20.0),
            dict(id="front", x=30.0, y=0.0, heading=0.0, speed=15.0),
        ]
    )
    m = pair_scores(frame)
    # Ego rear (rho 1 s, a_acc 3.5, b_min 4), front b_max 8:
    # 20*1 + 3.5/2 + 23.5^2/8 - 15^2/16 = 20 + 1.75 + 69.03125 - 14.0625 = 76.71875 m.
    # Seen from the front car the rear one is "other" with rho 2 s:
    # 20*2 + 3.5*4/2 + 27^2/8 - 15^2/16 = 40 + 7 + 91.125 - 14.0625 = 124.0625 m.
    assert m["rss_lon"] == pytest.approx([76.71875, 124.0625])
    # Gap 30 - 4.5 = 25.5 m: both orders violate RSS.
    assert m["rss_lon_margin"] == pytest.approx([25.5 - 76.71875, 25.5 - 124.0625])


def test_rss_longitudinal_opposite_directions(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=10.0),
            dict(id="oncoming", x=100.0, y=0.0, heading=math.pi, speed=10.0),
        ]
    )
    m = pair_scores(frame)
    # ego (correct lane, rho 1, b 3): 10 + 1.75 + 13.5^2 / 6 = 42.125;
    # other (rho 2, b_min 4): 20 + 7 + 17^2 / 8 = 63.125; total 105.25 m.
    assert m["rss_lon"][0] == pytest.approx(105.25)
    # Moving apart: no longitudinal constraint.
    apart = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=10.0),
            dict(id="away", x=-100.0, y=0.0, heading=math.pi, speed=10.0),
        ]
    )
    assert pair_scores(apart)["rss_lon"][0] == 0.0


def test_rss_lateral_worked_example():
    # Other car 3.5 m to the left drifting toward the ego at 0.5 m/s.
    frame = Frame.from_kinematics(
        step=0,
        time=0.0,
        agent_id=["ego", "left"],
        kind=[0, 0],
        x=[0.0, 0.0],
        y=[0.0, 3.5],
        heading=[0.0, 0.0],
        speed=[20.0, math.hypot(20.0, 0.5)],
        vx=[20.0, 20.0],
        vy=[0.0, -0.5],
        length=[4.5, 4.5],
        width=[1.8, 1.8],
    )
    m = pair_scores(frame)
    # ego: 0.2 * 1^2 / 2 + (0.2)^2 / (2 * 0.8) = 0.125 m;
    # other (rho 2): 0.5*2 + 0.2*4/2 + 0.9^2 / 1.6 = 1.90625 m;
    # rss_lat = mu 0.1 + 2.03125 = 2.13125 m; gap 3.5 - 1.8 = 1.7 m.
    assert m["rss_lat"][0] == pytest.approx(2.13125)
    assert m["rss_lat_margin"][0] == pytest.approx(1.7 - 2.13125)


def test_rss_pedestrian_profile(frame_factory):
    frame = frame_factory(
        [
            dict(
                id="ped",
                kind=AgentKind.PEDESTRIAN,
                x=0.0,
                y=0.0,
                heading=0.0,
                speed=1.5,
                length=0.3,
                width=0.5,
            ),
            dict(
                id="ahead",
                kind=AgentKind.PEDESTRIAN,
                x=5.0,
                y=0.0,
                heading=0.0,
                speed=0.5,
                length=0.3,
                width=0.5,
            ),
        ]
    )
    # Pedestrian rear: rho 0.5, a 2, b_min 2, front b_max 4:
    # 1.5*0.5 + 2*0.25/2 + 2.5^2/4 - 0.5^2/8 = 0.75 + 0.25 + 1.5625 - 0.03125 = 2.53125 m.
    assert pair_scores(frame)["rss_lon"][0] == pytest.approx(2.53125)


def test_drf_zero_behind_and_maximal_on_the_path(frame_factory):
    p = DRFParams()

    def drf_of(x, y):
        frame = frame_factory(
            [
                dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=10.0),
                dict(
                    id="obj",
                    kind=AgentKind.PEDESTRIAN,
                    x=x,
                    y=y,
                    heading=0.0,
                    speed=0.0,
                    length=0.3,
                    width=0.3,
                ),
            ]
        )
        return pair_scores(frame)["drf"][0]

    # Look-ahead 3.5 s * 10 m/s = 35 m. On the path 10 m ahead the height is
    # p (10 - 35)^2 = 0.0064 * 625 = 4.0; over a 0.3 x 0.3 m box the risk is
    # about 0.09 m^2 * 4.0 = 0.36.
    assert drf_of(10.0, 0.0) == pytest.approx(0.36, rel=0.02)
    assert drf_of(-10.0, 0.0) == 0.0  # behind the ego: nothing
    assert drf_of(40.0, 0.0) == 0.0  # beyond the look-ahead
    on_path = drf_of(10.0, 0.0)
    assert on_path > drf_of(10.0, 0.5) > drf_of(10.0, 1.0) > 0.0
    assert drf_of(5.0, 0.0) > on_path  # the parabola is highest near the ego
    # The height itself, at the points named above.
    z = field_height(np.array([10.0, -1.0]), np.array([0.0, 0.0]), np.array([35.0, 35.0]), p)
    assert z == pytest.approx([4.0, 0.0])


def test_column_order_is_the_pairs_table_contract():
    # the Parquet column order follows the registry: new measures go at the end
    assert list(MEASURES) == ["field", "lane", "ttc_2d", "rss", "drf"]
    assert list(COLUMNS) == [
        "field", "energy", "alpha_lon", "alpha_lat", "distance",
        "ttc", "thw", "drac",
        "ttc_2d",
        "rss_lon", "rss_lat", "rss_lon_margin", "rss_lat_margin",
        "drf",
        # filled by a run's forecast (bridge.sim.forecast), after every measure's
        "risk_forecast", "risk_forecast_closing",
    ]  # fmt: skip
    measured = [c.name for m in ALL_MEASURES for c in m.columns]
    assert measured + [c.name for c in FORECAST_COLUMNS] == list(COLUMNS)


def test_every_column_declares_unit_and_direction():
    for name in (
        "ttc",
        "ttc_2d",
        "thw",
        "drac",
        "rss_lon",
        "rss_lat",
        "rss_lon_margin",
        "rss_lat_margin",
        "drf",
        "field",
    ):
        column = COLUMNS[name]
        assert column.unit and column.description
    assert COLUMNS["ttc"].higher_is_riskier is False
    assert COLUMNS["drac"].higher_is_riskier is True
    assert COLUMNS["rss_lon_margin"].higher_is_riskier is False
    with pytest.raises(ValueError):
        register(Measure("field", (), lambda f, p, c: {}))
    with pytest.raises(ValueError):
        register(Measure("another", (Column("ttc", "s", False, "dup"),), lambda f, p, c: {}))
    assert "another" not in MEASURES


def test_all_measures_on_random_frames_are_finite_or_documented_inf():
    rng = np.random.default_rng(5)
    n = 300
    frame = Frame.from_kinematics(
        step=0,
        time=0.0,
        agent_id=[f"a{k}" for k in range(n)],
        kind=rng.integers(0, 6, n).astype(np.int8),
        x=rng.uniform(0, 400, n),
        y=rng.uniform(0, 40, n),
        heading=rng.uniform(-np.pi, np.pi, n),
        speed=rng.uniform(0, 30, n),
        length=rng.uniform(0.3, 15, n),
        width=rng.uniform(0.3, 2.6, n),
        lane=rng.choice(["a", "b", "c"], n),
        lane_pos=rng.uniform(0, 400, n),
    )
    scores = score_frame(frame)
    for name, values in scores.measures.items():
        assert values.shape == (scores.pairs.size,)
        if name in ("ttc", "thw", "drac"):
            continue  # NaN off follower pairs, by definition
        assert not np.isnan(values).any(), name


def test_ttc_2d_prefilter_changes_no_result():
    """The circumscribed-circle shortcut only skips pairs whose full test gives +inf."""
    from risknet.baselines.ttc2d import box_corners, boxes_overlap, first_hit, ttc_2d

    rng = np.random.default_rng(11)
    n = 200
    frame = Frame.from_kinematics(
        step=0,
        time=0.0,
        agent_id=[f"a{k}" for k in range(n)],
        kind=np.zeros(n, np.int8),
        x=rng.uniform(0, 150, n),
        y=rng.uniform(0, 30, n),
        heading=rng.uniform(-np.pi, np.pi, n),
        speed=rng.uniform(0, 30, n),
        length=rng.uniform(0.3, 15, n),
        width=rng.uniform(0.3, 2.6, n),
    )
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    off = i != j
    pairs = PairIndex(i[off].astype(np.int32), j[off].astype(np.int32))
    fast = ttc_2d(frame, pairs)["ttc_2d"]
    bi = box_corners(
        frame.x[pairs.i],
        frame.y[pairs.i],
        frame.heading[pairs.i],
        frame.length[pairs.i],
        frame.width[pairs.i],
    )
    bj = box_corners(
        frame.x[pairs.j],
        frame.y[pairs.j],
        frame.heading[pairs.j],
        frame.length[pairs.j],
        frame.width[pairs.j],
    )
    rel = np.stack(
        [frame.vx[pairs.i] - frame.vx[pairs.j], frame.vy[pairs.i] - frame.vy[pairs.j]], -1
    )
    full = np.minimum(first_hit(bi, rel, bj), first_hit(bj, -rel, bi))
    full = np.where(boxes_overlap(bi, bj), 0.0, full)
    assert np.isfinite(full).sum() > 100  # the fixture has real conflicts
    np.testing.assert_array_equal(fast, full)
