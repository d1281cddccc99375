"""The RiskNet interaction field, paper section 4.1, eq. (2)-(11).

Per ordered pair (ego i, other j):

    E       = 1/2 k_j C_j m_i m_j / (m_i + m_j) |v_i - v_j|^2           (2)
    F       = alpha_lon alpha_lat E / r_ij                               (4), (11)
    alpha_lon = max(0, (v0 + |v_i| cos th) / (v0 - |v_j| cos th))        (8)
    alpha_lat = exp(-beta sin^2 th)                                      (9)

and the per-ego total is the sum of F over the ego's pairs (eq. 5 / 11; see
:meth:`risknet.frame.PairScores.ego_totals`). Units: E in J, F in N (J/m).

The choices the paper leaves open, and how they are made here (every one a
field of :class:`FieldParams`):

- ``angle``: the paper's text calls th "the angle between the velocity
  vectors", but its Doppler argument (risk concentrated in the ego's direction
  of motion, ahead heavier than behind) only holds for the *bearing* of j seen
  from i's heading: th = atan2(y_j - y_i, x_j - x_i) - heading_i. With the
  velocity-angle reading two cars following each other get the same weight
  whether j is ahead or behind. Default: "bearing"; "velocity" uses
  th = heading_j - heading_i. Headings, not velocity directions, are used so
  that th is defined for standing agents too.
- ``wave_speed_mps`` (v0 of eq. 6-8): no value in the paper. It must exceed
  every agent's speed, otherwise the denominator of (8) crosses zero and the
  weight jumps from +inf to 0. 100 m/s (360 km/h) keeps it positive for all
  road traffic and gives a forward/backward ratio of about 3.4 at 30 m/s.
  Where v0 - |v_j| cos th <= 0 anyway, alpha_lon is 0 (the max(0, .) of (8)).
- ``beta``: the paper gives the range [0.5, 2]; default 1.0.
- ``k_by_kind`` (k_j in [0, 1]): the paper gives no values. Default 1.0 for
  every kind, i.e. the pure energy of the relative motion; mass already
  differentiates kinds through the reduced mass m_i m_j / (m_i + m_j).
- C_j, the environment: ``C_j = (1 + speeding_gain * max(0, |v_j| / limit_j - 1))
  * (lane_boundary_factor if i and j are on different known lanes else 1)``.
  An agent above its speed limit weighs more; a lane boundary between two
  agents may damp the pair (default 1.0 = no damping, the paper's form).
  Signal state is not in the Frame yet and does not enter C_j.
- ``min_distance_m``: r_ij is the centre distance of eq. (4); overlapping
  boxes can bring it to 0, so the divisor is max(r_ij, min_distance_m). The
  reported ``distance`` stays the true centre distance.

Known property, kept on purpose (paper-faithful): with equal velocities the
relative kinetic energy is 0, so F = 0 however close two agents are.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from risknet.frame import KIND_LABELS, AgentKind, Frame, PairIndex

ANGLE_CONVENTIONS = ("bearing", "velocity")


def _default_k() -> dict[str, float]:
    return {label: 1.0 for label in KIND_LABELS}


@dataclass(frozen=True)
class FieldParams:
    wave_speed_mps: float = 100.0
    """[m/s] v0 of eq. (6)-(8), the Doppler "wave speed"; must exceed agent speeds."""
    beta: float = 1.0
    """[-] lateral decay coefficient of eq. (9), paper range [0.5, 2]."""
    angle: str = "bearing"
    """"bearing" (of j from i's heading, default) or "velocity" (between headings)."""
    k_by_kind: dict[str, float] = field(default_factory=_default_k)
    """[-] k_j in [0, 1] per kind label of the *other* agent j."""
    speeding_gain: float = 1.0
    """[-] C_j grows by this much per unit of relative excess over the speed limit."""
    lane_boundary_factor: float = 1.0
    """[-] C_j multiplier when i and j are on different known lanes (1 = off)."""
    min_distance_m: float = 1.0
    """[m] lower bound of r_ij in the divisor of eq. (4), so overlaps stay finite."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.wave_speed_mps) and self.wave_speed_mps > 0):
            raise ValueError(f"wave_speed_mps must be > 0, got {self.wave_speed_mps}")
        if not (np.isfinite(self.beta) and self.beta >= 0):
            raise ValueError(f"beta must be >= 0, got {self.beta}")
        if self.angle not in ANGLE_CONVENTIONS:
            raise ValueError(f"angle must be one of {ANGLE_CONVENTIONS}, got {self.angle!r}")
        unknown = set(self.k_by_kind) - set(KIND_LABELS)
        if unknown:
            raise ValueError(f"k_by_kind has unknown kinds {sorted(unknown)}; known: {KIND_LABELS}")
        for label, value in self.k_by_kind.items():
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"k_by_kind[{label!r}] must lie in [0, 1], got {value}")
        # Kinds left out keep the default 1.0, so a TOML file may list only some.
        object.__setattr__(self, "k_by_kind", {**_default_k(), **self.k_by_kind})
        if self.speeding_gain < 0:
            raise ValueError(f"speeding_gain must be >= 0, got {self.speeding_gain}")
        if self.lane_boundary_factor < 0:
            raise ValueError(f"lane_boundary_factor must be >= 0, got {self.lane_boundary_factor}")
        if not (np.isfinite(self.min_distance_m) and self.min_distance_m > 0):
            raise ValueError(f"min_distance_m must be > 0, got {self.min_distance_m}")

    def k_table(self) -> np.ndarray:
        """k_j indexed by AgentKind value."""
        return np.array([self.k_by_kind[k.label] for k in AgentKind], dtype=np.float64)


def environment_factor(frame: Frame, pairs: PairIndex, params: FieldParams) -> np.ndarray:
    """C_j of eq. (2) for each pair: speeding of j and the lane boundary between i and j."""
    i, j = pairs.i, pairs.j
    limit = frame.speed_limit[j]
    has_limit = np.isfinite(limit) & (limit > 0)
    ratio = np.divide(frame.speed[j], limit, out=np.ones_like(limit), where=has_limit)
    c = 1.0 + params.speeding_gain * np.maximum(0.0, ratio - 1.0)
    if params.lane_boundary_factor != 1.0:
        lane_i, lane_j = frame.lane[i], frame.lane[j]
        crossed = (lane_i != "") & (lane_j != "") & (lane_i != lane_j)
        c = np.where(crossed, c * params.lane_boundary_factor, c)
    return c


def interaction_field(
    frame: Frame, pairs: PairIndex, params: FieldParams | None = None
) -> dict[str, np.ndarray]:
    """The field and its parts for every pair, each float64 ``[P]``.

    Returns ``field`` [N], ``energy`` [J], ``alpha_lon``, ``alpha_lat`` [-] and
    ``distance`` [m] (centre to centre).
    """
    p = params or FieldParams()
    i, j = pairs.i, pairs.j
    dx = frame.x[j] - frame.x[i]
    dy = frame.y[j] - frame.y[i]
    distance = np.hypot(dx, dy)

    m_i, m_j = frame.mass[i], frame.mass[j]
    reduced_mass = m_i * m_j / (m_i + m_j)
    dv2 = (frame.vx[i] - frame.vx[j]) ** 2 + (frame.vy[i] - frame.vy[j]) ** 2
    k_j = p.k_table()[frame.kind[j].astype(np.int64)]
    energy = 0.5 * k_j * environment_factor(frame, pairs, p) * reduced_mass * dv2

    if p.angle == "bearing":
        theta = np.arctan2(dy, dx) - frame.heading[i]
    else:
        theta = frame.heading[j] - frame.heading[i]
    cos_t = np.cos(theta)
    numerator = p.wave_speed_mps + frame.speed[i] * cos_t
    denominator = p.wave_speed_mps - frame.speed[j] * cos_t
    positive = denominator > 0
    alpha_lon = np.maximum(
        0.0, np.divide(numerator, denominator, out=np.zeros_like(numerator), where=positive)
    )
    alpha_lat = np.exp(-p.beta * np.sin(theta) ** 2)

    force = alpha_lon * alpha_lat * energy / np.maximum(distance, p.min_distance_m)
    return {
        "field": force,
        "energy": energy,
        "alpha_lon": alpha_lon,
        "alpha_lat": alpha_lat,
        "distance": distance,
    }
