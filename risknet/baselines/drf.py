"""Kolekar et al.'s driver's risk field (Nature Communications 2020), the paper's "NC Field".

The field lies along the ego's predicted path, ahead of it only. At arc length
s along the path and lateral offset y from it:

    height  a(s)     = p (s - d_la)^2            for 0 <= s <= d_la, else 0
    width   sigma(s) = m s + c                    (straight path)
    field   z(s, y)  = a(s) exp(-y^2 / (2 sigma(s)^2))

with the look-ahead distance d_la = max(t_la |v_ego|, d_min). The perceived
risk of an object is the field summed over its footprint times its cost:
``drf`` = cost(kind) x area x mean of z over a 3 x 3 grid of points on the
other agent's box (in m^2 x field units; the paper leaves the unit abstract).

Defaults are the fitted values reported by Kolekar et al. (p = 0.0064,
t_la = 3.5 s, c = 0.5 m, m = 0.001) as restated in a public DRF
implementation; docs/references.md lists another set seen in one reproduction
(p 0.4, t_la 2.75 s, m 0.3, c 2.55), selectable through the parameters.

The path is taken as straight along the ego's heading: the Frame carries no
steering angle, and with zero steer Kolekar's inner and outer widening
coefficients (k_1, k_2) have no effect. Everything behind the ego is 0: the
field is forward-looking by construction, which is the paper's criticism.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from risknet.frame import KIND_LABELS, AgentKind, Frame, PairIndex
from risknet.measure_types import Column, Measure

_GRID = np.array([-1.0 / 3.0, 0.0, 1.0 / 3.0])  # sample points at the centres of 3 x 3 cells


def _default_cost() -> dict[str, float]:
    return {label: 1.0 for label in KIND_LABELS}


@dataclass(frozen=True)
class DRFParams:
    p: float = 0.0064
    """[1/m^2] steepness of the parabolic height over the look-ahead (a dimensionless
    height, so the field summed over the other's box is in m^2)."""
    t_la_s: float = 3.5
    """[s] look-ahead time."""
    c_m: float = 0.5
    """[m] width of the field at the ego (a quarter of a car width)."""
    m: float = 0.001
    """[-] widening of the field per metre ahead."""
    min_lookahead_m: float = 1.0
    """[m] look-ahead distance of a standing ego."""
    cost_by_kind: dict[str, float] = field(default_factory=_default_cost)
    """[-] object cost per kind of the other agent (the paper gives no per-kind values)."""

    def __post_init__(self) -> None:
        for name in ("p", "t_la_s", "c_m", "min_lookahead_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")
        if not (np.isfinite(self.m) and self.m >= 0):
            raise ValueError(f"m must be >= 0, got {self.m}")
        unknown = set(self.cost_by_kind) - set(KIND_LABELS)
        if unknown:
            raise ValueError(f"cost_by_kind has unknown kinds {sorted(unknown)}")
        if any(v < 0 for v in self.cost_by_kind.values()):
            raise ValueError("cost_by_kind values must be >= 0")
        object.__setattr__(self, "cost_by_kind", {**_default_cost(), **self.cost_by_kind})


def field_height(s: np.ndarray, y: np.ndarray, d_la: np.ndarray, p: DRFParams) -> np.ndarray:
    """z(s, y) of the DRF: zero behind the ego and beyond the look-ahead."""
    inside = (s >= 0.0) & (s <= d_la)
    a = p.p * (s - d_la) ** 2
    sigma = p.m * np.maximum(s, 0.0) + p.c_m
    return np.where(inside, a * np.exp(-(y**2) / (2.0 * sigma**2)), 0.0)


def drf(frame: Frame, pairs: PairIndex, config) -> dict[str, np.ndarray]:
    p: DRFParams = config.drf
    i, j = pairs.i, pairs.j
    h_i = frame.heading[i]
    c, s = np.cos(h_i), np.sin(h_i)
    d_la = np.maximum(p.t_la_s * frame.speed[i], p.min_lookahead_m)
    # 3 x 3 sample points on the other agent's box, in world coordinates.
    cj, sj = np.cos(frame.heading[j]), np.sin(frame.heading[j])
    u = frame.length[j][:, None, None] * _GRID[None, :, None]  # along the other's heading
    v = frame.width[j][:, None, None] * _GRID[None, None, :]
    px = frame.x[j][:, None, None] + cj[:, None, None] * u - sj[:, None, None] * v
    py = frame.y[j][:, None, None] + sj[:, None, None] * u + cj[:, None, None] * v
    dx = px - frame.x[i][:, None, None]
    dy = py - frame.y[i][:, None, None]
    along = c[:, None, None] * dx + s[:, None, None] * dy
    across = -s[:, None, None] * dx + c[:, None, None] * dy
    z = field_height(along, across, d_la[:, None, None], p)
    cost = np.array([p.cost_by_kind[k.label] for k in AgentKind])[frame.kind[j].astype(np.int64)]
    area = frame.length[j] * frame.width[j]
    return {"drf": cost * area * z.mean(axis=(1, 2))}


def drf_fast(frame: Frame, pairs: PairIndex, config) -> dict[str, np.ndarray]:
    from risknet import fast  # numba compiles or loads its cache on first use

    return fast.drf_columns(frame, pairs, config.drf)


MEASURE = Measure(
    name="drf",
    columns=(Column("drf", "m^2", True, "Kolekar's driver's risk field over the other's box"),),
    compute=drf,
    fast=drf_fast,
)
