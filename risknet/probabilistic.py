"""Forecast risk: the RiskNet field over predicted modes, paper section 4.2.3, eq. (26)-(30).

At the forecast time t every agent j comes with L modes: probability pi_j^l,
mean positions mu_j^l(p) and covariances Lambda_j^l(p) at t + p dt,
p = 1..H (the predictor: H = 25 steps of dt = 0.2 s). For each scored pair
(ego i, other j):

    v_j^l(p)   = (mu_j^l(p) - x_j(t)) / (p dt)                 (26) mean velocity since t
    th_ij^l(p) from v_i and v_j^l(p), FieldParams.angle        (27)
    F_ij^l(p)  = eq. (2)-(10) on those positions and velocities
    E[F_ij(p)] = sum_l pi_j^l F_ij^l(p)                        (28)
    R_ij       = sum_p omega_p E[F_ij(p)],  sum_p omega_p = 1  (29)-(30) per pair
    R_i        = sum_j R_ij over the pairs of the present step (29)-(30), I_ij = the pairs

``risk_forecast`` (per pair and per agent) is that time-weighted expected field:
the field the ego can expect on average over the next H dt seconds. Units:
N/kg (= m/s^2) with the paper's unit mass, N with ``mass = "reduced"``.

What the field of mode l at step p uses (unchanged from :mod:`risknet.field`):
k_j and the environment factor C_j of j *at t* (the forecast has no lanes or
speed limits), the wave speed v0, beta, and r clipped at min_distance_m.
Headings at step p are the directions of the predicted velocities; where a
predicted speed is below ``min_speed_mps``, and for an ego at constant velocity
or static, the agent's heading at t is used (as the present field does).

The choices (fields of :class:`ForecastParams`):

- ``ego``: where the ego is at step p. "cv" (default): x_i(t) + v_i(t) p dt,
  velocity v_i(t). Eq. (27) uses the ego's current velocity, and the
  distance must move with the ego too, otherwise a car closing in on a
  slower one looks safer the further one looks ahead (it is the other who
  moves away from a fixed point). "static": the ego stays at x_i(t) with
  velocity v_i(t), the most literal reading. "modes": the ego's own predicted
  modes too, independent of j's: E[F] = sum_{l_i, l_j} pi_i pi_j F.
- ``mass``: "unit" (default), the paper's "unit-mass interaction energy"
  E = 1/2 k_j C_j |v_i - v_j^l(p)|^2, so a pedestrian and a truck count by
  their motion alone; "reduced" uses m_i m_j / (m_i + m_j) as the present field.
- ``omega`` (omega_p of eq. 30, normalised to sum 1): "uniform" (1/H,
  default), "decay" (exp(-p dt / tau_s): trust the near term, the
  uncertainty grows), "urgency" (proportional to p: weighs the end of the
  horizon, the issue's definition).

Agents without a forecast (too short a history) give NaN R_ij for the pairs
that have them as j, or as i with ``ego = "modes"``; the per-agent total sums
the finite R_ij (as :meth:`risknet.frame.PairScores.ego_totals` does), and is
NaN for an agent without a forecast under ``ego = "modes"``.

Known property of the paper's form, inherited from eq. (2): the energy is
1/2 |v_i - v_j|^2, so a mode moving at the ego's velocity has zero field
however close it comes.

A variant, ``risk_forecast_closing``: everything as above except the energy of
mode l at step p, which keeps only the closing component of the relative
velocity along the line between the two: with d = x_j^l(p) - x_i(p) (the
ego's position at step p per ``ego``), c = max(0, (v_i(p) - v_j^l(p)) . d / |d|)
and E = 1/2 k_j C_j [m] c^2 ([m] as ``mass``); where |d| < min_distance_m (an
overlap, the direction undefined) the full relative speed. Why: a pair that
keeps its distance (passing in the next lane, following at equal speed) carries
no closing energy however fast it passes; the energy that can only be
dissipated in a collision is the closing component (the same reasoning as
TTC's closing speed). With |v_i - v_j|^2, a car passing a truck at 16 m/s in
the next lane outweighs one merging at 2 m/s into the gap 3.5 m beside it, and
ordinary fast passing traffic sets any alarm threshold. The paper's form stays
``risk_forecast``; the variant is its own column beside it.

The risk map spreads each term over the cells c of a grid by the mode's
Gaussian: m_i(c) = sum_j sum_l sum_p omega_p pi_j^l F_ij^l(p) N(c; mu_j^l(p),
Lambda_j^l(p)), so that it integrates to R_i and shows where the forecast
risk comes from (paper Fig. 11).

Everything is broadcast over pairs x ego modes x modes x steps; pairs go in
blocks only to bound the memory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from risknet.field import FieldParams, environment_factor
from risknet.frame import Frame, PairIndex

if TYPE_CHECKING:
    from risknet.predict.forecast import Forecast

EGO_MOTIONS = ("cv", "static", "modes")
MASS_MODELS = ("unit", "reduced")
OMEGA_SCHEMES = ("uniform", "decay", "urgency")
_BLOCK_ELEMENTS = 1 << 21  # [pair, ego mode, mode, step] values per block, ~16 MB per array


@dataclass(frozen=True)
class ForecastParams:
    ego: str = "cv"
    """Ego at step p: "cv" (constant velocity, default), "static" or "modes"."""
    mass: str = "unit"
    """"unit" (paper's unit-mass energy, default) or "reduced" (m_i m_j / (m_i + m_j))."""
    omega: str = "uniform"
    """Step weights omega_p of eq. (30): "uniform", "decay" or "urgency"."""
    tau_s: float = 2.0
    """[s] decay time of omega = "decay": omega_p ~ exp(-p dt / tau)."""
    dt_s: float = 0.2
    """[s] step of the forecasts (the predictor's 0.2 s); others are refused."""
    steps: int = 25
    """[-] horizon steps H scored (the first H of a forecast): 25 x 0.2 s = 5 s."""
    min_speed_mps: float = 0.1
    """[m/s] below this predicted speed the heading is the agent's heading at t."""

    def __post_init__(self) -> None:
        for key, allowed in (("ego", EGO_MOTIONS), ("mass", MASS_MODELS), ("omega", OMEGA_SCHEMES)):
            if getattr(self, key) not in allowed:
                raise ValueError(f"{key} must be one of {allowed}, got {getattr(self, key)!r}")
        for key in ("tau_s", "dt_s"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number of seconds, got {value}")
        if not (isinstance(self.steps, int) and self.steps >= 1):
            raise ValueError(f"steps must be an integer >= 1, got {self.steps!r}")
        if not (np.isfinite(self.min_speed_mps) and self.min_speed_mps >= 0):
            raise ValueError(f"min_speed_mps must be >= 0, got {self.min_speed_mps}")


@dataclass(frozen=True, eq=False)
class ModeForecast:
    """Predicted modes of some agents of a Frame, made at the frame's time t.

    F agents with a forecast, L modes, H steps at t + dt_s, ..., t + H dt_s.
    """

    index: np.ndarray  # [F] int, row of each forecast agent in the Frame
    prob: np.ndarray  # [F, L] pi^l, each row sums to 1
    mean: np.ndarray  # [F, L, H, 2] [m] world frame
    cov: np.ndarray  # [F, L, H, 2, 2] [m^2]
    dt_s: float = 0.2  # [s]

    @property
    def modes(self) -> int:
        return int(self.prob.shape[1])

    @property
    def steps(self) -> int:
        return int(self.mean.shape[2])

    @classmethod
    def from_prediction(
        cls, frame: Frame, prediction: Forecast, keep: np.ndarray | None = None
    ) -> ModeForecast:
        """From a :class:`risknet.predict.forecast.Forecast`, agents matched by id
        (vectorised); ``keep``: the prediction's rows to use (default all)."""
        rows = np.arange(len(prediction.agent_id)) if keep is None else np.asarray(keep)
        want = np.asarray(prediction.agent_id, dtype=object)[rows].astype(str)
        ids = np.asarray(frame.agent_id, dtype=object).astype(str)
        order = np.argsort(ids, kind="stable")
        pos = np.minimum(np.searchsorted(ids, want, sorter=order), max(ids.size - 1, 0))
        index = order[pos] if ids.size else np.zeros(0, dtype=np.int64)
        missing = want[(ids[index] != want)] if ids.size else want
        if missing.size:
            raise ValueError(f"forecast agents not in the frame: {missing[:5].tolist()}")
        return cls(
            index=index.astype(np.int64),
            prob=prediction.probabilities[rows],
            mean=prediction.positions[rows],
            cov=prediction.covariances[rows],
            dt_s=float(prediction.horizon_s[0]),
        )


def kinematic_means(frame: Frame, steps: int, dt_s: float, accel: bool) -> np.ndarray:
    """``[N, H, 2]`` [m]: constant velocity from each agent's state, with ``accel`` its
    longitudinal acceleration along the heading too; a braking agent stops at
    standstill instead of reversing."""
    t = dt_s * np.arange(1, steps + 1)  # [H] s
    v = np.stack([frame.vx, frame.vy], -1)[:, None]  # [N, 1, 2]
    if not accel:  # constant velocity: x + v t, exactly
        return np.stack([frame.x, frame.y], -1)[:, None] + v * t[None, :, None]
    a = frame.accel  # [m/s^2] along the heading
    t_stop = np.where(a < 0, frame.speed / np.maximum(-a, 1e-12), np.inf)
    te = np.minimum(t[None], t_stop[:, None])[..., None]  # [N, H, 1]
    a_vec = (a[:, None] * np.stack([np.cos(frame.heading), np.sin(frame.heading)], -1))[:, None]
    return np.stack([frame.x, frame.y], -1)[:, None] + v * te + 0.5 * a_vec * te**2


def _kinematic_forecast(
    frame: Frame, steps: int, dt_s: float, sigma0_m: float, sigma_growth_mps: float, accel: bool
) -> ModeForecast:
    t = dt_s * np.arange(1, steps + 1)  # [H] s
    mean = kinematic_means(frame, steps, dt_s, accel)
    var = sigma0_m**2 + (sigma_growth_mps * t) ** 2  # [H] m^2
    cov = var[None, :, None, None] * np.eye(2)
    n = frame.n
    return ModeForecast(
        index=np.arange(n),
        prob=np.ones((n, 1)),
        mean=mean[:, None],
        cov=np.broadcast_to(cov, (n, 1, steps, 2, 2)).copy(),
        dt_s=dt_s,
    )


def cv_forecast(
    frame: Frame,
    steps: int = 25,
    dt_s: float = 0.2,
    sigma0_m: float = 0.5,
    sigma_growth_mps: float = 0.5,
) -> ModeForecast:
    """One constant-velocity mode per agent; isotropic covariance growing with t:
    sigma^2(t) = sigma0_m^2 + (sigma_growth_mps t)^2 [m^2] (a velocity error of
    sigma_growth_mps on top of a position error of sigma0_m)."""
    return _kinematic_forecast(frame, steps, dt_s, sigma0_m, sigma_growth_mps, accel=False)


def ca_forecast(
    frame: Frame,
    steps: int = 25,
    dt_s: float = 0.2,
    sigma0_m: float = 0.5,
    sigma_growth_mps: float = 0.5,
) -> ModeForecast:
    """As :func:`cv_forecast` with the frame's longitudinal ``accel`` along the
    heading; a braking agent stops at standstill and stays there."""
    return _kinematic_forecast(frame, steps, dt_s, sigma0_m, sigma_growth_mps, accel=True)


def omega_weights(fparams: ForecastParams, steps: int | None = None) -> np.ndarray:
    """omega_p of eq. (30) for p = 1..steps (default fparams.steps), summing to 1, ``[H]``."""
    p = np.arange(1, (steps or fparams.steps) + 1, dtype=np.float64)
    if fparams.omega == "uniform":
        w = np.ones_like(p)
    elif fparams.omega == "decay":
        w = np.exp(-(p - 1) * fparams.dt_s / fparams.tau_s)  # shifted: same ratio, no underflow
    else:
        w = p
    return w / w.sum()


class _Motion(NamedTuple):
    """Per agent of the frame and mode, each ``[N, L, H]`` (NaN rows: no forecast):
    position [m], velocity [m/s], speed [m/s], unit heading vector; prob ``[N, L]``."""

    prob: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    speed: np.ndarray
    hx: np.ndarray
    hy: np.ndarray


def _mode_motion(frame: Frame, fc: ModeForecast, fparams: ForecastParams) -> _Motion:
    """Positions and the eq. (26) velocities of every mode, scattered onto the frame's rows."""
    h = fparams.steps
    idx = np.asarray(fc.index, dtype=np.int64)
    pos = np.full((frame.n, fc.modes, h, 2), np.nan)
    pos[idx] = fc.mean[:, :, :h]
    prob = np.full((frame.n, fc.modes), np.nan)
    prob[idx] = fc.prob
    t = fparams.dt_s * np.arange(1, h + 1)
    x, y = pos[..., 0], pos[..., 1]
    vx, vy = (x - frame.x[:, None, None]) / t, (y - frame.y[:, None, None]) / t
    speed = np.hypot(vx, vy)
    moving = speed >= fparams.min_speed_mps
    safe = np.where(moving, speed, 1.0)
    hx = np.where(moving, vx / safe, np.cos(frame.heading)[:, None, None])
    hy = np.where(moving, vy / safe, np.sin(frame.heading)[:, None, None])
    return _Motion(prob, x, y, vx, vy, speed, hx, hy)


def _ego_motion(frame: Frame, fparams: ForecastParams) -> _Motion:
    """The ego as one mode of probability 1: at constant velocity ("cv") or standing ("static")."""
    h = fparams.steps
    t = fparams.dt_s * np.arange(1, h + 1) if fparams.ego == "cv" else np.zeros(h)

    def per_step(a: np.ndarray) -> np.ndarray:  # [N] -> [N, 1, H]
        return np.broadcast_to(a[:, None, None], (frame.n, 1, h))

    return _Motion(
        prob=np.ones((frame.n, 1)),
        x=frame.x[:, None, None] + frame.vx[:, None, None] * t,
        y=frame.y[:, None, None] + frame.vy[:, None, None] * t,
        vx=per_step(frame.vx),
        vy=per_step(frame.vy),
        speed=per_step(frame.speed),
        hx=per_step(np.cos(frame.heading)),
        hy=per_step(np.sin(frame.heading)),
    )


def _mode_terms(
    ego: _Motion, other: _Motion, i: np.ndarray, j: np.ndarray, coef: np.ndarray, p: FieldParams
) -> tuple[np.ndarray, np.ndarray]:
    """pi_j^l sum_{l_i} pi_i^{l_i} F_ij^{l_i l}(p) for one block of pairs, ``[B, L, H]``:
    the paper's and the closing-energy variant's, in that order.

    Axes of the field: [pair, ego mode, mode, step]; the weights as in
    :func:`risknet.field.interaction_field`, with cos and sin of theta taken
    from unit vectors (the same angle, without atan2/cos/sin on every element).
    The two share everything but the energy.
    """
    e = [a[i][:, :, None] for a in (ego.x, ego.y, ego.vx, ego.vy, ego.speed, ego.hx, ego.hy)]
    o = [a[j][:, None] for a in (other.x, other.y, other.vx, other.vy, other.speed)]
    (xi, yi, vxi, vyi, speed_i, hxi, hyi), (xj, yj, vxj, vyj, speed_j) = e, o
    dx, dy = xj - xi, yj - yi
    distance = np.sqrt(dx * dx + dy * dy)
    # the direction to j; (1, 0) where they coincide, as atan2(0, 0)
    apart = distance > 0
    safe = np.where(apart, distance, 1.0)
    rx, ry = np.where(apart, dx / safe, 1.0), dy / safe
    dvx, dvy = vxi - vxj, vyi - vyj
    relative = dvx * dvx + dvy * dvy  # |v_i - v_j|^2, the paper's
    closing = dvx * rx + dvy * ry  # > 0: they approach each other
    np.maximum(closing, 0.0, out=closing)
    closing *= closing
    np.copyto(closing, relative, where=distance < p.min_distance_m)  # overlap: no direction
    if p.angle == "bearing":
        ux, uy = rx, ry
    else:
        ux, uy = other.hx[j][:, None], other.hy[j][:, None]
    cos_t = ux * hxi + uy * hyi
    sin_t = uy * hxi - ux * hyi
    numerator = p.wave_speed_mps + speed_i * cos_t
    denominator = p.wave_speed_mps - speed_j * cos_t
    weight = np.divide(numerator, denominator, out=np.zeros_like(numerator), where=denominator > 0)
    np.maximum(weight, 0.0, out=weight)  # alpha_lon
    sin_t *= sin_t
    sin_t *= -p.beta
    weight *= np.exp(sin_t, out=sin_t)  # alpha_lat
    weight *= coef[:, None, None, None] / np.maximum(distance, p.min_distance_m)
    pi_i, pi_j = ego.prob[i], other.prob[j][:, :, None]
    relative *= weight  # F = alpha_lon alpha_lat E / r, the energy coef |dv|^2 or coef c^2
    closing *= weight
    return (
        np.einsum("bk,bklh->blh", pi_i, relative) * pi_j,
        np.einsum("bk,bklh->blh", pi_i, closing) * pi_j,
    )


def _pair_terms(
    frame: Frame,
    pairs: PairIndex,
    forecast: ModeForecast,
    params: FieldParams,
    fparams: ForecastParams,
    reference: bool,
    sum_modes: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """pi_j^l E_{l_i}[F_ij^l(p)] for every pair, mode of j and step, ``[P, L, H]``: the
    paper's and the closing-energy variant's; the compiled kernel
    (:func:`risknet.fast.forecast_kernel`) unless ``reference``, the numpy
    definition below (:func:`_mode_terms`). ``sum_modes``: summed over l, ``[P, H]``."""
    if not np.isclose(forecast.dt_s, fparams.dt_s):
        raise ValueError(f"forecast step {forecast.dt_s} s differs from dt_s = {fparams.dt_s} s")
    if forecast.steps < fparams.steps:
        raise ValueError(f"forecast has {forecast.steps} steps, steps = {fparams.steps} asked")
    other = _mode_motion(frame, forecast, fparams)
    ego = other if fparams.ego == "modes" else _ego_motion(frame, fparams)
    i, j = pairs.i.astype(np.int64), pairs.j.astype(np.int64)
    k_j = params.k_table()[frame.kind[j].astype(np.int64)]
    coef = 0.5 * k_j * environment_factor(frame, pairs, params)
    if fparams.mass == "reduced":
        coef = coef * frame.mass[i] * frame.mass[j] / (frame.mass[i] + frame.mass[j])
    if not reference:
        from risknet.fast import forecast_kernel

        shape = (pairs.size, 1 if sum_modes else forecast.modes, fparams.steps)
        out, out_closing = np.zeros(shape), np.zeros(shape)

        def kernel_args(m: _Motion) -> list[np.ndarray]:  # the kernel's order, contiguous
            names = ("x", "y", "vx", "vy", "speed", "hx", "hy", "prob")
            return [np.ascontiguousarray(getattr(m, k), dtype=np.float64) for k in names]

        forecast_kernel(
            i, j, np.ascontiguousarray(coef, dtype=np.float64),
            *kernel_args(ego), *kernel_args(other),
            params.wave_speed_mps, params.beta, params.angle == "bearing", params.min_distance_m,
            out, out_closing,
        )  # fmt: skip
        return (out[:, 0], out_closing[:, 0]) if sum_modes else (out, out_closing)
    out = np.empty((pairs.size, forecast.modes, fparams.steps))
    out_closing = np.empty_like(out)
    block = max(1, _BLOCK_ELEMENTS // (ego.prob.shape[1] * forecast.modes * fparams.steps))
    for s in range(0, pairs.size, block):  # blocks of pairs, to bound the memory
        b = slice(s, s + block)
        out[b], out_closing[b] = _mode_terms(ego, other, i[b], j[b], coef[b], params)
    return (out.sum(axis=1), out_closing.sum(axis=1)) if sum_modes else (out, out_closing)


def forecast_risk(
    frame: Frame,
    pairs: PairIndex,
    forecast: ModeForecast,
    params: FieldParams | None = None,
    fparams: ForecastParams | None = None,
    reference: bool = False,
) -> dict[str, np.ndarray]:
    """The forecast risk of eq. (26)-(30) for every pair and agent.

    Returns ``risk_forecast`` [P] (R_ij), ``expected_field`` [P, H] (E[F_ij(p)],
    eq. 28), ``agent_risk_forecast`` [N] (R_i) and ``omega`` [H]; and the same
    with the closing energy (module docstring): ``risk_forecast_closing`` [P],
    ``expected_field_closing`` [P, H] and ``agent_risk_forecast_closing`` [N].
    Units: N/kg with mass = "unit", N with "reduced"; NaN where a forecast is
    missing.
    """
    params = params or FieldParams()
    fparams = fparams or ForecastParams()
    expected, expected_closing = _pair_terms(
        frame, pairs, forecast, params, fparams, reference, sum_modes=True
    )
    omega = omega_weights(fparams)
    missing = None
    if fparams.ego == "modes":
        missing = np.ones(frame.n, dtype=bool)
        missing[np.asarray(forecast.index, dtype=np.int64)] = False

    def totals(expected: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # R_ij [P], R_i [N]
        risk = expected @ omega
        finite = np.where(np.isfinite(risk), risk, 0.0)
        agent = np.bincount(pairs.i, weights=finite, minlength=frame.n).astype(np.float64)
        if missing is not None:
            agent[missing] = np.nan
        return risk, agent

    risk, agent = totals(expected)
    risk_closing, agent_closing = totals(expected_closing)
    return {
        "risk_forecast": risk,
        "expected_field": expected,
        "agent_risk_forecast": agent,
        "omega": omega,
        "risk_forecast_closing": risk_closing,
        "expected_field_closing": expected_closing,
        "agent_risk_forecast_closing": agent_closing,
    }


@dataclass(frozen=True, eq=False)
class RiskMap:
    """The probabilistic risk map of one ego on a regular grid."""

    x_m: np.ndarray  # [nx] [m] cell centres
    y_m: np.ndarray  # [ny] [m]
    density: np.ndarray  # [ny, nx] risk per m^2 (N/kg/m^2 with unit mass)
    cell_area_m2: float

    def total(self) -> float:
        """The integral over the grid; R_i where the grid covers the modes."""
        return float(self.density.sum() * self.cell_area_m2)


#: bounds of one risk map's work: 25 M cells (200 MB of float64) and 2e9 Gaussian
#: evaluations (about 20 s; the default 0.5 m cells of a highway scene take 1e6)
MAX_MAP_CELLS = 25_000_000
MAX_MAP_EVALUATIONS = 2_000_000_000


def risk_map(
    frame: Frame,
    pairs: PairIndex,
    forecast: ModeForecast,
    ego: int,
    params: FieldParams | None = None,
    fparams: ForecastParams | None = None,
    *,
    cell_m: float = 0.5,
    bounds_m: tuple[float, float, float, float] | None = None,
    closing: bool = False,
) -> RiskMap:
    """The risk map of the agent in row ``ego``, integrating to its R_i:
    m_i(c) = sum_j,l,p omega_p pi_j^l F_ij^l(p) N(c; mu_j^l(p), Lambda_j^l(p)).

    ``bounds_m`` = (x_min, x_max, y_min, y_max) [m]; None covers every weighted
    mode to 4 sigma (and the ego). Every Gaussian is widened by half a cell's
    area, so the cell sums match the integral (within about 1e-4) whatever the
    cell size, and the map is smoothed by about one cell. With ego = "modes" the
    ego's modes enter only through the weights. ``closing``: the map of the
    closing-energy variant (``agent_risk_forecast_closing``) instead.
    """
    params = params or FieldParams()
    fparams = fparams or ForecastParams()
    slot = np.full(frame.n, -1, dtype=np.int64)
    slot[np.asarray(forecast.index, dtype=np.int64)] = np.arange(len(forecast.index))
    mine = np.flatnonzero((pairs.i == ego) & (slot[pairs.j] >= 0))  # j has a forecast
    sub = PairIndex(pairs.i[mine], pairs.j[mine])
    terms = _pair_terms(frame, sub, forecast, params, fparams, False)[1 if closing else 0]
    weight = terms * omega_weights(fparams)
    h, rows = fparams.steps, slot[sub.j]
    mean = forecast.mean[rows, :, :h].reshape(-1, 2)  # [K, 2], K = pairs x modes x steps
    cov = forecast.cov[rows, :, :h].reshape(-1, 2, 2)
    weight = weight.reshape(-1)
    keep = np.isfinite(weight) & (weight != 0)
    mean, cov, weight = mean[keep], cov[keep], weight[keep]
    # Each Gaussian widened by half a cell's area (sigma^2 + cell^2 / 2 per axis): the
    # cell sums then integrate even a Gaussian far narrower than a cell (the early
    # steps of a forecast) to within about 1e-4, at the price of smoothing the map by
    # about one cell.
    cov = cov + (0.5 * cell_m * cell_m) * np.eye(2)

    if bounds_m is None:
        sx, sy = 4 * np.sqrt(cov[:, 0, 0]), 4 * np.sqrt(cov[:, 1, 1])
        x, y = np.append(mean[:, 0], frame.x[ego]), np.append(mean[:, 1], frame.y[ego])
        sx, sy = np.append(sx, 0.0), np.append(sy, 0.0)
        bounds_m = ((x - sx).min(), (x + sx).max(), (y - sy).min(), (y + sy).max())
    x0, x1, y0, y1 = bounds_m
    nx = max(1, int(np.ceil((x1 - x0) / cell_m)))
    ny = max(1, int(np.ceil((y1 - y0) / cell_m)))
    if nx * ny > MAX_MAP_CELLS:
        raise ValueError(
            f"a map of {nx:,} x {ny:,} cells of {cell_m:g} m is over {MAX_MAP_CELLS:,} cells: "
            "use a larger cell or smaller bounds"
        )
    xs, ys = x0 + cell_m * (np.arange(nx) + 0.5), y0 + cell_m * (np.arange(ny) + 0.5)
    density = _splat(mean, cov, weight, x0, y0, cell_m, nx, ny).reshape(ny, nx)
    return RiskMap(xs, ys, density, cell_m * cell_m)


def _splat(
    mean: np.ndarray,
    cov: np.ndarray,
    weight: np.ndarray,
    x0: float,
    y0: float,
    cell_m: float,
    nx: int,
    ny: int,
) -> np.ndarray:
    """sum_k weight_k N(c; mean_k, cov_k) at the cell centres c, flat ``[ny * nx]``.

    Each Gaussian is evaluated on a square window of cells around its mean
    covering at least 4 sigma each way (the window lost ~1e-4 of its mass);
    windows come in power-of-two sizes, one batch per size, so that one wide
    mode does not widen them all.
    """
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * d - b * b
    if (det <= 0).any():
        raise ValueError("risk_map needs positive-definite covariances")
    norm = weight / (2 * np.pi * np.sqrt(det))
    reach = np.ceil(4 * np.sqrt(np.maximum(a, d)) / cell_m)  # [cells] each way
    half = 2 ** np.ceil(np.log2(np.maximum(reach, 1))).astype(np.int64)
    evaluations = int(((2 * half + 1) ** 2).sum())
    if evaluations > MAX_MAP_EVALUATIONS:
        raise ValueError(
            f"a map at {cell_m:g} m cells needs {evaluations:,} Gaussian evaluations, over "
            f"{MAX_MAP_EVALUATIONS:,}: use a larger cell"
        )
    col = np.floor((mean[:, 0] - x0) / cell_m).astype(np.int64)
    row = np.floor((mean[:, 1] - y0) / cell_m).astype(np.int64)
    out = np.zeros(nx * ny)
    for h in np.unique(half):  # window sizes, a handful
        offsets = np.arange(-h, h + 1)
        members = np.flatnonzero(half == h)
        block = max(1, _BLOCK_ELEMENTS // offsets.size**2)
        for s in range(0, members.size, block):  # blocks of Gaussians, to bound the memory
            k = members[s : s + block]
            ix = col[k, None] + offsets  # [K, W]
            iy = row[k, None] + offsets
            dx = (x0 + cell_m * (ix + 0.5) - mean[k, 0, None])[:, None, :]  # [K, 1, W]
            dy = (y0 + cell_m * (iy + 0.5) - mean[k, 1, None])[:, :, None]  # [K, W, 1]
            q = d[k, None, None] * dx**2 - 2 * b[k, None, None] * dx * dy + a[k, None, None] * dy**2
            value = norm[k, None, None] * np.exp(-0.5 * q / det[k, None, None])
            inside = ((ix >= 0) & (ix < nx))[:, None, :] & ((iy >= 0) & (iy < ny))[:, :, None]
            flat = iy[:, :, None] * nx + ix[:, None, :]
            out += np.bincount(flat[inside], weights=value[inside], minlength=nx * ny)
    return out
