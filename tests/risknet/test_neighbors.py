import math

import numpy as np
import pytest

from risknet.frame import AgentKind, Frame
from risknet.neighbors import NeighborParams, interacting_pairs


def random_frame(rng, n, size=600.0):
    kind = rng.integers(0, len(AgentKind), n).astype(np.int8)
    return Frame.from_kinematics(
        step=0,
        time=0.0,
        agent_id=[f"a{k}" for k in range(n)],
        kind=kind,
        x=rng.uniform(0, size, n),
        y=rng.uniform(0, size / 4, n),
        heading=rng.uniform(-np.pi, np.pi, n),
        speed=rng.uniform(0, 35, n),
        length=np.full(n, 4.5),
        width=np.full(n, 1.8),
    )


def brute_force(frame, p):
    """Dense N x N version of the indicator, written independently of the module."""
    dx = frame.x[None, :] - frame.x[:, None]
    dy = frame.y[None, :] - frame.y[:, None]
    close = np.hypot(dx, dy) <= p.radius_m
    np.fill_diagonal(close, False)
    if p.opposing_lateral_cutoff_m is not None:
        h = frame.heading
        opposing = np.cos(h[:, None] - h[None, :]) < np.cos(np.deg2rad(p.opposing_angle_deg))
        ux = np.cos(h)[:, None] - np.cos(h)[None, :]
        uy = np.sin(h)[:, None] - np.sin(h)[None, :]
        norm = np.hypot(ux, uy)
        with np.errstate(invalid="ignore", divide="ignore"):
            lat = np.abs(ux * dy - uy * dx) / norm
        road = frame.kind != AgentKind.PEDESTRIAN
        both_road = road[:, None] & road[None, :]
        close &= ~(opposing & both_road & (lat > p.opposing_lateral_cutoff_m))
    i, j = np.nonzero(close)
    return set(zip(i.tolist(), j.tolist(), strict=True))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("cutoff", [None, 4.0])
# about 20, 50 and 180 neighbours per agent: the compiled search's single pass
# (a buffer of 64 per agent on average) and its count-then-fill fallback both run;
# up to SMALL_GROUP agents (64) it tests every pair, above it looks in the cells
@pytest.mark.parametrize("n, size", [(40, 150.0), (64, 150.0), (65, 150.0), (150, 600.0),
                                     (400, 600.0), (1500, 600.0)])  # fmt: skip
def test_equals_brute_force(seed, cutoff, n, size):
    rng = np.random.default_rng(seed)
    frame = random_frame(rng, n, size)
    p = NeighborParams(radius_m=60.0, opposing_lateral_cutoff_m=cutoff)
    expected = brute_force(frame, p)
    for reference in (True, False):
        pairs = interacting_pairs(frame, p, reference=reference)
        got = set(zip(pairs.i.tolist(), pairs.j.tolist(), strict=True))
        assert len(got) == pairs.size  # no duplicates
        assert got == expected
        assert pairs.i.dtype == np.int32 and pairs.j.dtype == np.int32
        # sorted by (i, j): the pairs table's row order is deterministic
        key = pairs.i.astype(np.int64) * frame.n + pairs.j
        assert np.all(np.diff(key) > 0)


def test_a_pair_exactly_one_radius_apart_is_found_by_the_grid_too():
    # Above SMALL_GROUP agents the compiled search looks in cells of the radius. Here
    # floor() puts a and b, exactly 100 m apart, two cells apart in cells of exactly
    # 100 m; the reference (distance <= radius) keeps the pair, so the grid must.
    n = 73
    x = np.full(n, 1000.0)
    y = 5000.0 + 500.0 * np.arange(n)  # the others: far from a and b, and each other
    x[0], y[0] = -77.38363937861686, 50.0  # the lowest x: the cells' origin
    a, b = 1, 2
    x[a], y[a] = 22.616360621383123, 0.0
    x[b], y[b] = 122.61636062138312, 0.0
    assert math.hypot(x[b] - x[a], y[b] - y[a]) == 100.0
    frame = Frame.from_kinematics(step=0, time=0.0, agent_id=[f"a{k}" for k in range(n)],
                                  kind=np.zeros(n, dtype=np.int8), x=x, y=y,
                                  heading=np.zeros(n), speed=np.zeros(n),
                                  length=np.full(n, 4.5), width=np.full(n, 1.8))  # fmt: skip
    p = NeighborParams(radius_m=100.0, opposing_lateral_cutoff_m=None)
    for reference in (True, False):
        pairs = interacting_pairs(frame, p, reference=reference)
        got = set(zip(pairs.i.tolist(), pairs.j.tolist(), strict=True))
        assert got == {(a, b), (b, a)}, reference


def test_oncoming_carriageway_is_excluded_but_adjacent_oncoming_lane_kept(frame_factory):
    frame = frame_factory(
        [
            dict(id="east", x=0.0, y=0.0, heading=0.0, speed=30.0),
            dict(id="west_far", x=40.0, y=8.0, heading=np.pi, speed=30.0),  # behind a median
            dict(id="west_near", x=40.0, y=3.2, heading=np.pi, speed=15.0),  # undivided road
        ]
    )
    pairs = interacting_pairs(frame)
    got = set(zip(pairs.i.tolist(), pairs.j.tolist(), strict=True))
    assert (0, 1) not in got and (1, 0) not in got
    assert (0, 2) in got and (2, 0) in got
    everything = interacting_pairs(frame, NeighborParams(opposing_lateral_cutoff_m=None))
    assert everything.size == 6


def test_oncoming_carriageway_excluded_while_ego_changes_lanes(frame_factory):
    # Seen in a highway run: an eastbound car changing lanes (heading tilted by
    # 0.033 rad) and a westbound car 88 m ahead behind a 3 m median (lane
    # centres 7.1 m apart). Measured across the ego's tilted heading the offset
    # is only 4.2 m; across the common axis it is 5.6 m, above the 4 m cutoff.
    frame = frame_factory(
        [
            dict(id="eb", x=176.6, y=-3.86, heading=0.033, speed=30.2),
            dict(id="wb", x=264.6, y=3.25, heading=np.pi, speed=33.5),
        ]
    )
    assert interacting_pairs(frame).size == 0


def test_small_frames():
    rng = np.random.default_rng(0)
    for reference in (True, False):
        assert interacting_pairs(random_frame(rng, 0), reference=reference).size == 0
        assert interacting_pairs(random_frame(rng, 1), reference=reference).size == 0
