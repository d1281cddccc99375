"""The forecast risk of eq. (26)-(30), and its closing-energy variant: the vectorised
code against a plain loop reference, and hand-computed fixtures.

Unless a test says otherwise: v0 = 100 m/s, beta = 1, k = 1, no speed limit
(C = 1), two cars of 1500 kg (reduced mass 750 kg).
"""

import dataclasses
import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest

from risknet.config import ConfigError, EngineConfig, config_from_dict, with_overrides
from risknet.field import FieldParams, interaction_field
from risknet.frame import AgentKind, Frame, PairIndex
from risknet.probabilistic import (
    EGO_MOTIONS,
    MASS_MODELS,
    OMEGA_SCHEMES,
    ForecastParams,
    ModeForecast,
    ca_forecast,
    cv_forecast,
    forecast_risk,
    omega_weights,
    risk_map,
)


def all_pairs(n: int) -> PairIndex:
    i, j = np.array([(a, b) for a in range(n) for b in range(n) if a != b], dtype=np.int32).T
    return PairIndex(i, j)


# --- the reference: the test's definition of eq. (26)-(30), explicit loops ---------------


def reference_field(p: FieldParams, coef, ego, other, closing=False) -> float:
    """Eq. (2)-(10) for one ego state and one state of j: (x, y, vx, vy, speed, heading).

    ``closing``: the energy of the closing component of v_i - v_j along the line
    from i to j only, the full relative speed where the two are closer than
    min_distance_m."""
    xi, yi, vxi, vyi, si, hi = ego
    xj, yj, vxj, vyj, sj, hj = other
    energy = coef * ((vxi - vxj) ** 2 + (vyi - vyj) ** 2)
    gap = math.hypot(xj - xi, yj - yi)
    if closing and gap >= p.min_distance_m:
        speed = ((vxi - vxj) * (xj - xi) + (vyi - vyj) * (yj - yi)) / gap
        energy = coef * max(0.0, speed) ** 2
    if p.angle == "bearing":
        theta = math.atan2(yj - yi, xj - xi) - hi
    else:
        theta = hj - hi
    den = p.wave_speed_mps - sj * math.cos(theta)
    alpha_lon = max(0.0, (p.wave_speed_mps + si * math.cos(theta)) / den) if den > 0 else 0.0
    alpha_lat = math.exp(-p.beta * math.sin(theta) ** 2)
    r = max(math.hypot(xj - xi, yj - yi), p.min_distance_m)
    return alpha_lon * alpha_lat * energy / r


def reference_forecast_risk(frame, pairs, fc, p: FieldParams, fp: ForecastParams, closing=False):
    """``(R_ij [P], R_i [N])`` by loops over pairs, steps, ego modes and modes; of the
    closing-energy variant with ``closing``."""
    row = {int(a): k for k, a in enumerate(fc.index)}
    steps, dt = fp.steps, fp.dt_s
    raw = {
        "uniform": [1.0] * steps,
        "decay": [math.exp(-q * dt / fp.tau_s) for q in range(1, steps + 1)],
        "urgency": [float(q) for q in range(1, steps + 1)],
    }[fp.omega]
    omega = [w / sum(raw) for w in raw]

    def mode_state(a, mode, q):  # eq. (26): mean velocity since t
        mx, my = fc.mean[row[a], mode, q - 1]
        vx, vy = (mx - frame.x[a]) / (q * dt), (my - frame.y[a]) / (q * dt)
        speed = math.hypot(vx, vy)
        heading = math.atan2(vy, vx) if speed >= fp.min_speed_mps else frame.heading[a]
        return fc.prob[row[a], mode], (mx, my, vx, vy, speed, heading)

    def c_j(i, j):  # eq. (2)'s C_j, written here: speeding of j, then the lane boundary
        limit, c = frame.speed_limit[j], 1.0
        if math.isfinite(limit) and limit > 0:
            c += p.speeding_gain * max(0.0, frame.speed[j] / limit - 1.0)
        lane_i, lane_j = frame.lane[i], frame.lane[j]
        if lane_i and lane_j and lane_i != lane_j:
            c *= p.lane_boundary_factor
        return c

    env = [c_j(int(a), int(b)) for a, b in zip(pairs.i, pairs.j, strict=True)]
    risk = np.full(pairs.size, np.nan)
    for k in range(pairs.size):
        i, j = int(pairs.i[k]), int(pairs.j[k])
        if j not in row or (fp.ego == "modes" and i not in row):
            continue
        mass = 1.0
        if fp.mass == "reduced":
            mass = frame.mass[i] * frame.mass[j] / (frame.mass[i] + frame.mass[j])
        coef = 0.5 * p.k_by_kind[AgentKind(int(frame.kind[j])).label] * env[k] * mass
        total = 0.0
        for q in range(1, steps + 1):
            t = {"cv": q * dt, "static": 0.0, "modes": None}[fp.ego]
            if fp.ego == "modes":
                egos = [mode_state(i, li, q) for li in range(fc.modes)]
            else:
                xi, yi = frame.x[i] + frame.vx[i] * t, frame.y[i] + frame.vy[i] * t
                state = (xi, yi, frame.vx[i], frame.vy[i], frame.speed[i], frame.heading[i])
                egos = [(1.0, state)]
            expected = 0.0
            for pi_i, ego in egos:
                for mode in range(fc.modes):
                    pi_j, other = mode_state(j, mode, q)
                    expected += pi_i * pi_j * reference_field(p, coef, ego, other, closing)
            total += omega[q - 1] * expected
        risk[k] = total
    agent = np.zeros(frame.n)
    for k in range(pairs.size):
        if np.isfinite(risk[k]):
            agent[pairs.i[k]] += risk[k]
    if fp.ego == "modes":
        for a in range(frame.n):
            if a not in row:
                agent[a] = np.nan
    return risk, agent


def random_scene(seed=0, n=6, modes=3, steps=25, speed_max=25.0, sigma_min=0.5):
    """A scene of mixed kinds, one standing agent, the last agent without a forecast."""
    rng = np.random.default_rng(seed)
    kinds = [AgentKind.CAR, AgentKind.TRUCK, AgentKind.PEDESTRIAN, AgentKind.CAR, AgentKind.BICYCLE]
    speed = rng.uniform(2.0, speed_max, n)
    speed[1] = 0.0  # standing: its heading is the fallback
    frame = Frame.from_kinematics(
        step=0,
        time=0.0,
        agent_id=[f"a{k}" for k in range(n)],
        kind=[int(kinds[k % len(kinds)]) for k in range(n)],
        x=rng.uniform(-30, 30, n),
        y=rng.uniform(-10, 10, n),
        heading=rng.uniform(-np.pi, np.pi, n),
        speed=speed,
        length=np.full(n, 4.5),
        width=np.full(n, 1.8),
        lane=["l0", "l1", "l0", "l1", "l0", "l1"][:n],
        speed_limit=np.where(np.arange(n) % 2 == 0, 10.0, np.nan),
    )
    have = np.arange(n - 1)
    t = 0.2 * np.arange(1, steps + 1)
    v = np.stack([frame.vx, frame.vy], -1)[have, None, None]
    curve = rng.normal(0, 1.5, (len(have), modes, 1, 2))
    start = np.stack([frame.x, frame.y], -1)[have, None, None]
    mean = start + v * t[:, None] + 0.5 * curve * t[:, None] ** 2
    mean[1, 0] = start[1, 0]  # the standing agent's first mode stays put: zero velocity
    prob = rng.dirichlet(np.ones(modes), len(have))
    angle = rng.uniform(0, np.pi, (len(have), modes, 1))
    rot = np.stack([np.cos(angle), -np.sin(angle), np.sin(angle), np.cos(angle)], -1)
    rot = np.broadcast_to(rot.reshape(len(have), modes, 1, 2, 2), (len(have), modes, steps, 2, 2))
    sd = sigma_min + rng.uniform(0, 0.3, (len(have), modes, 1, 2)) * t[:, None]
    cov = rot @ (sd[..., None] * np.eye(2) * sd[..., None, :]) @ np.swapaxes(rot, -1, -2)
    return frame, ModeForecast(index=have, prob=prob, mean=mean, cov=cov, dt_s=0.2)


@pytest.mark.parametrize("reference", [False, True], ids=["kernel", "numpy"])
@pytest.mark.parametrize("angle", ["bearing", "velocity"])
@pytest.mark.parametrize(
    "ego,mass,omega", list(itertools.product(EGO_MOTIONS, MASS_MODELS, OMEGA_SCHEMES))
)
def test_vectorised_equals_the_loop_reference(ego, mass, omega, angle, reference):
    frame, fc = random_scene()
    pairs = all_pairs(frame.n)
    params = FieldParams(angle=angle, lane_boundary_factor=0.7, k_by_kind={"pedestrian": 0.5})
    fparams = ForecastParams(ego=ego, mass=mass, omega=omega, tau_s=1.5)
    out = forecast_risk(frame, pairs, fc, params, fparams, reference=reference)
    risk, agent = reference_forecast_risk(frame, pairs, fc, params, fparams)
    np.testing.assert_allclose(out["risk_forecast"], risk, rtol=1e-10, atol=0)
    np.testing.assert_allclose(out["agent_risk_forecast"], agent, rtol=1e-10, atol=0)
    risk_c, agent_c = reference_forecast_risk(frame, pairs, fc, params, fparams, closing=True)
    np.testing.assert_allclose(out["risk_forecast_closing"], risk_c, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(out["agent_risk_forecast_closing"], agent_c, rtol=1e-10, atol=1e-14)
    assert out["expected_field"].shape == out["expected_field_closing"].shape == (pairs.size, 25)
    # the closing energy is a part of the whole: never more, and less in this scene
    finite = np.isfinite(risk)
    assert (
        out["risk_forecast_closing"][finite] <= out["risk_forecast"][finite] * (1 + 1e-12)
    ).all()
    assert out["risk_forecast_closing"][finite].sum() < out["risk_forecast"][finite].sum()
    # the agent without a forecast: NaN as j, and as i when the ego's modes are used
    no_fc = frame.n - 1
    for key in ("risk_forecast", "risk_forecast_closing"):
        assert np.isnan(out[key][pairs.j == no_fc]).all()
        assert np.isnan(out[key][pairs.i == no_fc]).all() == (ego == "modes")
        assert np.isfinite(out[key][(pairs.i != no_fc) & (pairs.j != no_fc)]).all()


def test_blocks_of_pairs_give_the_same_numbers(monkeypatch):
    import risknet.probabilistic as prob

    frame, fc = random_scene(seed=3)
    pairs = all_pairs(frame.n)
    fparams = ForecastParams(ego="modes")
    whole = forecast_risk(frame, pairs, fc, fparams=fparams, reference=True)
    monkeypatch.setattr(prob, "_BLOCK_ELEMENTS", 3 * 3 * 25 * 4)  # 4 pairs per block
    blocked = forecast_risk(frame, pairs, fc, fparams=fparams, reference=True)
    for key in ("risk_forecast", "risk_forecast_closing"):
        np.testing.assert_array_equal(whole[key], blocked[key])


# --- hand-computed fixtures ------------------------------------------------------------


def moved(frame: Frame, t: float) -> Frame:
    """The frame after t seconds at constant velocity."""
    return dataclasses.replace(frame, x=frame.x + frame.vx * t, y=frame.y + frame.vy * t)


def test_constant_velocity_mode_reproduces_the_present_field_at_each_step(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=30.0, speed_limit=25.0),
            dict(id="lead", x=40.0, y=0.0, heading=0.0, speed=20.0, speed_limit=25.0),
            dict(id="merge", x=20.0, y=4.0, heading=-0.2, speed=28.0, speed_limit=25.0),
            dict(id="walker", x=60.0, y=-8.0, heading=1.5, speed=1.4, kind=AgentKind.PEDESTRIAN),
        ]
    )
    pairs = all_pairs(frame.n)
    out = forecast_risk(frame, pairs, cv_forecast(frame), fparams=ForecastParams(mass="reduced"))
    for p in range(1, 26):
        present = interaction_field(moved(frame, 0.2 * p), pairs)["field"]
        np.testing.assert_allclose(out["expected_field"][:, p - 1], present, rtol=1e-9)


def test_one_mode_with_probability_one_is_the_deterministic_case(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=20.0),
            dict(id="cutter", x=30.0, y=3.5, heading=0.0, speed=15.0),
        ]
    )
    pairs = PairIndex(np.array([0], dtype=np.int32), np.array([1], dtype=np.int32))
    t = 0.2 * np.arange(1, 26)
    # a cut-in: accelerating at 1 m/s^2 along x, drifting into the ego's lane at 0.7 m/s
    cut_in = np.stack([30.0 + 15.0 * t + 0.5 * t**2, 3.5 - 0.7 * t], -1)
    cov = np.broadcast_to(np.eye(2), (1, 3, 25, 2, 2))
    rng = np.random.default_rng(1)
    others = cut_in + rng.normal(0, 5, (2, 25, 2))
    three = ModeForecast(
        np.array([1]), np.array([[1.0, 0.0, 0.0]]), np.stack([cut_in, *others])[None], cov
    )
    one = ModeForecast(np.array([1]), np.ones((1, 1)), cut_in[None, None], cov[:, :1])
    fparams = ForecastParams(mass="reduced")
    out = forecast_risk(frame, pairs, three, fparams=fparams)
    assert out["risk_forecast"] == pytest.approx(
        forecast_risk(frame, pairs, one, fparams=fparams)["risk_forecast"], rel=1e-12
    )
    for p in range(1, 26):
        # the deterministic state at step p: the ego at constant velocity, the cutter on
        # its mode with the eq. (26) velocity
        v = (cut_in[p - 1] - [30.0, 3.5]) / t[p - 1]
        state = frame_factory(
            [
                dict(id="ego", x=20.0 * t[p - 1], y=0.0, heading=0.0, speed=20.0),
                dict(
                    id="cutter",
                    x=cut_in[p - 1, 0],
                    y=cut_in[p - 1, 1],
                    heading=math.atan2(v[1], v[0]),
                    speed=math.hypot(*v),
                ),
            ]
        )
        present = interaction_field(state, pairs)["field"]
        assert out["expected_field"][0, p - 1] == pytest.approx(present[0], rel=1e-9)


def test_static_ego_sees_less_risk_when_closing_in(frame_factory):
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=30.0),
            dict(id="lead", x=20.0, y=0.0, heading=0.0, speed=20.0),
        ]
    )
    pairs = PairIndex(np.array([0], dtype=np.int32), np.array([1], dtype=np.int32))
    fc = cv_forecast(frame, steps=2, dt_s=0.5)

    def risk(ego):
        fp = ForecastParams(ego=ego, dt_s=0.5, steps=2)  # unit mass, uniform weights
        return forecast_risk(frame, pairs, fc, fparams=fp)["risk_forecast"][0]

    # unit mass: E = 0.5 * (30 - 20)^2 = 50 J/kg; the lead is ahead at every step:
    # alpha_lon = (100 + 30) / (100 - 20) = 1.625, alpha_lat = 1, so F = 81.25 / r.
    # cv: the gap is 20 - 10 t: r = 15 at t = 0.5 s, 10 at t = 1 s;
    #     R = (81.25 / 15 + 81.25 / 10) / 2 = 81.25 / 12 = 6.7708 N/kg.
    # static: the ego stays at 0, r = 20 + 20 t = 30 and 40;
    #     R = (81.25 / 30 + 81.25 / 40) / 2 = 81.25 * 7 / 240 = 2.3698 N/kg.
    assert risk("cv") == pytest.approx(81.25 / 12)
    assert risk("static") == pytest.approx(81.25 * 7 / 240)


# --- the closing-energy variant ----------------------------------------------------------


def one_pair() -> PairIndex:
    return PairIndex(np.array([0], dtype=np.int32), np.array([1], dtype=np.int32))


@pytest.mark.parametrize("ego", EGO_MOTIONS)
def test_side_by_side_at_equal_speed_has_no_closing_risk(frame_factory, ego):
    # adjacent lanes, 3.5 m apart, both at 30 m/s: the relative velocity is 0, so the
    # paper's energy is 0 and so is its closing component. Steps of 0.25 s (20 of
    # them, 5 s) keep the eq. (26) velocities exact in binary floating point.
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=30.0),
            dict(id="beside", x=2.0, y=3.5, heading=0.0, speed=30.0),
        ]
    )
    fc = cv_forecast(frame, steps=20, dt_s=0.25)
    fparams = ForecastParams(ego=ego, dt_s=0.25, steps=20)
    out = forecast_risk(frame, all_pairs(2), fc, fparams=fparams)
    assert out["risk_forecast"].tolist() == [0.0, 0.0]
    assert out["risk_forecast_closing"].tolist() == [0.0, 0.0]
    assert out["agent_risk_forecast_closing"].tolist() == [0.0, 0.0]


def test_passing_in_the_next_lane_has_little_closing_risk(frame_factory):
    # The ego (36 m/s) passes a truck (20 m/s) in the next lane, 3.5 m to its left,
    # the truck's centre 4.8 m ahead at t. Constant velocities, unit mass, k = C = 1:
    # at step p the truck is dx = 4.8 - 16 * 0.2 p ahead, dy = 3.5 to the side, and
    # v_i - v_j = (16, 0) m/s throughout.
    # Paper's energy at every step: 1/2 * 16^2 = 128 J/kg.
    # Closing: c = max(0, 16 dx / r), nonzero at p = 1 only (dx = 1.6; dx < 0 after).
    # p = 1: r = sqrt(1.6^2 + 3.5^2) = 3.84838 m, cos = 1.6 / r = 0.41576,
    #   sin^2 = 3.5^2 / r^2 = 0.82714; alpha_lon = (100 + 36 cos) / (100 - 20 cos)
    #   = 1.25394, alpha_lat = exp(-0.82714) = 0.43730;
    #   paper: F = 1.25394 * 0.43730 * 128 / 3.84838 = 18.238 N/kg;
    #   closing: c = 16 cos = 6.6522 m/s, E = c^2 / 2 = 22.126 J/kg, F = 3.1526 N/kg.
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=36.0),
            dict(id="truck", x=4.8, y=3.5, heading=0.0, speed=20.0, kind=AgentKind.TRUCK),
        ]
    )
    out = forecast_risk(frame, one_pair(), cv_forecast(frame))
    assert out["expected_field"][0, 0] == pytest.approx(18.238, abs=1e-3)
    assert out["expected_field_closing"][0, 0] == pytest.approx(3.1526, abs=1e-4)
    paper, closing = [], []
    for p in range(1, 26):
        dx, dy = 4.8 - 3.2 * p, 3.5
        r = math.hypot(dx, dy)
        weight = (100 + 36 * dx / r) / (100 - 20 * dx / r) * math.exp(-((dy / r) ** 2)) / r
        paper.append(weight * 128.0)
        closing.append(weight * 0.5 * max(0.0, 16 * dx / r) ** 2)
    np.testing.assert_allclose(out["expected_field"][0], paper, rtol=1e-9)
    np.testing.assert_allclose(out["expected_field_closing"][0], closing, rtol=1e-9)
    assert (out["expected_field_closing"][0, 1:] == 0).all()  # behind: they part
    assert out["risk_forecast_closing"][0] == pytest.approx(3.1526 / 25, rel=1e-4)
    assert out["risk_forecast"][0] == pytest.approx(sum(paper) / 25, rel=1e-9)
    assert out["risk_forecast"][0] > 20 * out["risk_forecast_closing"][0]


@pytest.mark.parametrize("mass", MASS_MODELS)
@pytest.mark.parametrize("ego", EGO_MOTIONS)
def test_head_on_along_one_line_is_all_closing(frame_factory, ego, mass):
    # 200 m apart, closing at 35 m/s: they do not meet within the 5 s horizon, and the
    # whole relative velocity lies along the line between them at every step
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=20.0),
            dict(id="oncoming", x=200.0, y=0.0, heading=math.pi, speed=15.0),
        ]
    )
    t = 0.2 * np.arange(1, 26)
    line = np.stack([20.0 * t, 200.0 - 15.0 * t], 0)  # exactly on y = 0
    mean = np.stack([line, np.zeros_like(line)], -1)[:, None]  # [2, 1, 25, 2]
    cov = np.broadcast_to(np.eye(2), (2, 1, 25, 2, 2))
    fc = ModeForecast(np.arange(2), np.ones((2, 1)), mean, cov)
    out = forecast_risk(frame, all_pairs(2), fc, fparams=ForecastParams(ego=ego, mass=mass))
    assert (out["risk_forecast"] > 0).all()
    # equal up to rounding: the closing speed squared is |dv|^2 computed another way
    for key in ("expected_field", "risk_forecast", "agent_risk_forecast"):
        np.testing.assert_allclose(out[f"{key}_closing"], out[key], rtol=1e-13, atol=0)


def test_overlapping_pairs_keep_the_full_relative_speed(frame_factory):
    # j starts 0.5 m beside the ego and drifts away at 0.5 m/s: closer than
    # min_distance_m = 1 m for p <= 4 (the direction is undefined there: the full
    # relative speed counts), receding after (no closing energy)
    frame = frame_factory(
        [
            dict(id="ego", x=0.0, y=0.0, heading=0.0, speed=10.0),
            dict(id="drift", x=0.0, y=0.5, heading=0.0, speed=10.0),
        ]
    )
    t = 0.2 * np.arange(1, 26)
    mean = np.stack([10.0 * t, 0.5 + 0.5 * t], -1)[None, None]
    fc = ModeForecast(
        np.array([1]), np.ones((1, 1)), mean, np.broadcast_to(np.eye(2), (1, 1, 25, 2, 2))
    )
    out = forecast_risk(frame, one_pair(), fc)
    paper, closing = out["expected_field"][0], out["expected_field_closing"][0]
    assert (paper > 0).all()
    np.testing.assert_array_equal(closing[:4], paper[:4])
    assert (closing[5:] == 0).all()
    fparams = ForecastParams()
    risk, _ = reference_forecast_risk(frame, one_pair(), fc, FieldParams(), fparams, closing=True)
    assert out["risk_forecast_closing"] == pytest.approx(risk, rel=1e-10)


@pytest.mark.parametrize("ego", EGO_MOTIONS)
def test_risk_map_integrates_to_the_agent_risk(ego):
    frame, fc = random_scene(seed=2, speed_max=10.0, sigma_min=0.8)
    pairs = all_pairs(frame.n)
    fparams = ForecastParams(ego=ego, omega="decay")
    total = forecast_risk(frame, pairs, fc, fparams=fparams)["agent_risk_forecast"][0]
    grid = risk_map(frame, pairs, fc, 0, fparams=fparams, cell_m=1.0)
    assert total > 0
    assert grid.total() == pytest.approx(total, rel=0.02)
    assert grid.density.shape == (grid.y_m.size, grid.x_m.size)
    assert (grid.density >= 0).all()
    # the densest cell lies near a mode of a neighbour, not at an arbitrary place
    y, x = np.unravel_index(grid.density.argmax(), grid.density.shape)
    near = np.hypot(fc.mean[..., 0] - grid.x_m[x], fc.mean[..., 1] - grid.y_m[y]).min()
    assert near < 5.0


def test_a_risk_map_too_large_to_compute_is_refused_before_it_is_allocated(monkeypatch):
    import risknet.probabilistic as probabilistic

    frame, fc = random_scene(seed=2, speed_max=10.0, sigma_min=0.8)
    pairs = all_pairs(frame.n)
    grid = risk_map(frame, pairs, fc, 0, cell_m=1.0)
    cells = grid.density.size
    monkeypatch.setattr(probabilistic, "MAX_MAP_CELLS", cells - 1)
    with pytest.raises(ValueError, match=f"over {cells - 1:,} cells"):
        risk_map(frame, pairs, fc, 0, cell_m=1.0)
    monkeypatch.setattr(probabilistic, "MAX_MAP_CELLS", cells)
    monkeypatch.setattr(probabilistic, "MAX_MAP_EVALUATIONS", 1000)
    with pytest.raises(ValueError, match="Gaussian evaluations, over 1,000") as refused:
        risk_map(frame, pairs, fc, 0, cell_m=1.0)
    evaluations = int(str(refused.value).split(" needs ")[1].split()[0].replace(",", ""))
    monkeypatch.setattr(probabilistic, "MAX_MAP_EVALUATIONS", evaluations)
    assert risk_map(frame, pairs, fc, 0, cell_m=1.0).total() == grid.total()  # at the bounds


def test_risk_map_of_the_closing_variant_integrates_to_its_agent_risk():
    frame, fc = random_scene(seed=2, speed_max=10.0, sigma_min=0.8)
    pairs = all_pairs(frame.n)
    out = forecast_risk(frame, pairs, fc)
    total = out["agent_risk_forecast_closing"][0]
    grid = risk_map(frame, pairs, fc, 0, cell_m=1.0, closing=True)
    assert 0 < total < out["agent_risk_forecast"][0]
    assert grid.total() == pytest.approx(total, rel=0.02)


def test_risk_map_integrates_gaussians_far_narrower_than_a_cell():
    # the first steps of a fitted CV forecast have sigmas of about 1 cm
    frame, fc = random_scene(seed=3, speed_max=10.0, sigma_min=0.5)
    narrow = ModeForecast(fc.index, fc.prob, fc.mean, fc.cov * 1e-4)  # sigma / 100
    pairs = all_pairs(frame.n)
    total = forecast_risk(frame, pairs, narrow)["agent_risk_forecast"][0]
    for cell in (0.25, 0.5, 2.0):
        grid = risk_map(frame, pairs, narrow, 0, cell_m=cell)
        assert grid.total() == pytest.approx(total, rel=1e-3), cell


def test_risk_map_equals_the_dense_sum_of_gaussians():
    frame, fc = random_scene(seed=4, n=3, speed_max=5.0, sigma_min=0.8)
    pairs = all_pairs(3)  # ego 0 scores agent 1 only: agent 2 has no forecast
    fparams = ForecastParams(omega="urgency")
    grid = risk_map(frame, pairs, fc, 0, fparams=fparams, cell_m=1.0)
    omega = omega_weights(fparams)
    one = PairIndex(np.array([0], dtype=np.int32), np.array([1], dtype=np.int32))
    cx, cy = np.meshgrid(grid.x_m, grid.y_m)
    dense = np.zeros_like(cx)
    for mode in range(fc.modes):
        alone = ModeForecast(
            fc.index, np.ones((2, 1)), fc.mean[:, mode : mode + 1], fc.cov[:, mode : mode + 1]
        )
        field = forecast_risk(frame, one, alone, fparams=fparams)["expected_field"][0]  # F^l(p)
        for p in range(25):
            # widened by half a cell's area, as risk_map does (its docstring)
            mu, cov = fc.mean[1, mode, p], fc.cov[1, mode, p] + 0.5 * 1.0**2 * np.eye(2)
            d = np.stack([cx - mu[0], cy - mu[1]], -1)
            q = np.einsum("...a,ab,...b->...", d, np.linalg.inv(cov), d)
            gauss = np.exp(-0.5 * q) / (2 * np.pi * np.sqrt(np.linalg.det(cov)))
            dense += omega[p] * fc.prob[1, mode] * field[p] * gauss
    np.testing.assert_allclose(grid.density, dense, rtol=0, atol=1e-4 * dense.max())


def test_omega_weights():
    for omega in OMEGA_SCHEMES:
        assert omega_weights(ForecastParams(omega=omega)).sum() == pytest.approx(1.0)
    uniform = omega_weights(ForecastParams())
    assert uniform == pytest.approx(np.full(25, 1 / 25))
    slow = omega_weights(ForecastParams(omega="decay", tau_s=1e9))
    assert slow == pytest.approx(uniform, rel=1e-8)
    decay = omega_weights(ForecastParams(omega="decay", tau_s=1.0))
    assert decay[1] / decay[0] == pytest.approx(math.exp(-0.2))
    urgency = omega_weights(ForecastParams(omega="urgency"))
    assert urgency == pytest.approx(np.arange(1, 26) / 325)  # 1 + ... + 25 = 325


@pytest.mark.parametrize(
    "key,value",
    [
        ("ego", "future"),
        ("mass", "kg"),
        ("omega", "x"),
        ("tau_s", 0.0),
        ("dt_s", -0.2),
        ("steps", 0),
        ("min_speed_mps", -1.0),
    ],
)
def test_bad_parameters_name_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        ForecastParams(**{key: value})


def test_forecast_section_of_the_engine_config():
    with pytest.raises(ConfigError, match="omega"):
        config_from_dict({"forecast": {"omega": "x"}})
    with pytest.raises(ConfigError, match="forecast.steps"):
        config_from_dict({"forecast": {"steps": 2.5}})
    config = with_overrides(EngineConfig(), ["forecast.ego=modes", "forecast.tau_s=3"])
    assert config.forecast == ForecastParams(ego="modes", tau_s=3.0)
    assert EngineConfig().to_dict()["forecast"] == dataclasses.asdict(ForecastParams())


def test_a_forecast_on_another_step_or_too_short_is_refused(frame_factory):
    frame = frame_factory([dict(id="a", speed=10.0), dict(id="b", x=20.0, speed=5.0)])
    with pytest.raises(ValueError, match="dt_s"):
        forecast_risk(frame, all_pairs(2), cv_forecast(frame, dt_s=0.1))
    with pytest.raises(ValueError, match="steps"):
        forecast_risk(frame, all_pairs(2), cv_forecast(frame, steps=10))


def test_kinematic_forecasts(frame_factory):
    frame = dataclasses.replace(
        frame_factory([dict(id="brake", speed=10.0), dict(id="go", y=5.0, heading=math.pi / 2)]),
        accel=np.array([-4.0, 2.0]),
    )
    cv = cv_forecast(frame, sigma0_m=0.5, sigma_growth_mps=0.4)
    assert cv.mean[0, 0, 9] == pytest.approx([20.0, 0.0])  # 10 m/s for 2 s
    assert cv.cov[0, 0, 24] == pytest.approx(np.eye(2) * (0.25 + (0.4 * 5.0) ** 2))
    ca = ca_forecast(frame)
    assert ca.mean[0, 0, 4] == pytest.approx([10.0 - 2.0, 0.0])  # 1 s: 10 t - 4 t^2 / 2
    assert ca.mean[0, 0, 24] == pytest.approx([12.5, 0.0])  # stopped: 10^2 / (2 * 4)
    assert ca.mean[1, 0, 24] == pytest.approx([0.0, 5.0 + 25.0])  # from rest: 2 * 5^2 / 2


def test_from_prediction_matches_agents_by_id(frame_factory):
    frame = frame_factory([dict(id="a"), dict(id="b", x=10.0)])
    pred = SimpleNamespace(
        agent_id=np.array(["b"], dtype=object),
        horizon_s=0.2 * np.arange(1, 26),
        positions=np.zeros((1, 2, 25, 2)),
        covariances=np.broadcast_to(np.eye(2), (1, 2, 25, 2, 2)),
        probabilities=np.array([[0.3, 0.7]]),
    )
    fc = ModeForecast.from_prediction(frame, pred)
    assert fc.index.tolist() == [1] and fc.modes == 2 and fc.steps == 25
    assert fc.dt_s == pytest.approx(0.2)
    stranger = SimpleNamespace(**{**vars(pred), "agent_id": np.array(["zz"], dtype=object)})
    with pytest.raises(ValueError, match="not in the frame"):
        ModeForecast.from_prediction(frame, stranger)
