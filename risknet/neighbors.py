"""The interaction indicator I_ij of the paper (eq. 3): which ordered pairs are scored.

The paper leaves I_ij open. Here a pair interacts when:

1. the centres are at most ``radius_m`` apart (a KD-tree query, so the cost
   grows with N x neighbours, not N^2), and
2. it is not an *opposing separated* pair: two road vehicles (anything but
   pedestrians) heading in nearly opposite directions (more than
   ``opposing_angle_deg`` apart) whose lateral offset, measured across the
   bisector of their headings (one offset per pair), exceeds
   ``opposing_lateral_cutoff_m``. On a
   highD-like motorway this removes the oncoming carriageway behind the
   median, whose 60 m/s closing speed would otherwise dominate every ranking
   without any physical possibility of contact; oncoming traffic in the
   adjacent lane of an undivided road (offset about one lane width) and
   left-turn conflicts at junctions stay in. Set the cutoff to ``None`` for
   the radius-only indicator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from risknet.frame import AgentKind, Frame, PairIndex


@dataclass(frozen=True)
class NeighborParams:
    radius_m: float = 100.0
    """[m] centre-to-centre distance within which two agents may interact."""
    opposing_lateral_cutoff_m: float | None = 4.0
    """[m] opposing road vehicles further apart than this across their headings
    do not interact (a median or island separates them); None disables."""
    opposing_angle_deg: float = 150.0
    """[deg] heading difference above which two vehicles count as opposing."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"radius_m must be a positive number of metres, got {self.radius_m}")
        if self.opposing_lateral_cutoff_m is not None and self.opposing_lateral_cutoff_m < 0:
            raise ValueError("opposing_lateral_cutoff_m must be >= 0 or None")
        if not 90.0 <= self.opposing_angle_deg <= 180.0:
            raise ValueError("opposing_angle_deg must lie in [90, 180]")


def _unordered_within_radius(frame: Frame, radius_m: float) -> np.ndarray:
    """Unordered pairs (a < b) with centre distance <= radius, sorted, shape [P, 2]."""
    # imported here: only the reference path needs scipy, which is slow to import
    from scipy.spatial import cKDTree

    if frame.n < 2:
        return np.empty((0, 2), dtype=np.int64)
    tree = cKDTree(np.column_stack([frame.x, frame.y]))
    pairs = tree.query_pairs(radius_m, output_type="ndarray")
    if pairs.shape[0] == 0:
        return np.empty((0, 2), dtype=np.int64)
    pairs = np.sort(pairs, axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order]


def _opposing_separated(
    frame: Frame, a: np.ndarray, b: np.ndarray, p: NeighborParams
) -> np.ndarray:
    dx = frame.x[b] - frame.x[a]
    dy = frame.y[b] - frame.y[a]
    ha, hb = frame.heading[a], frame.heading[b]
    opposing = np.cos(ha - hb) < np.cos(np.deg2rad(p.opposing_angle_deg))
    # Lateral offset across the common axis of travel: the bisector of a's
    # heading and b's reversed heading. A lane change tilts one heading by a
    # few hundredths of a radian; the bisector halves that tilt, which keeps
    # the offset of two oncoming vehicles 100 m apart within about 2 m.
    ux = np.cos(ha) - np.cos(hb)
    uy = np.sin(ha) - np.sin(hb)
    lateral = np.abs(ux * dy - uy * dx) / np.maximum(np.hypot(ux, uy), 1e-12)
    road = (frame.kind[a] != AgentKind.PEDESTRIAN) & (frame.kind[b] != AgentKind.PEDESTRIAN)
    cutoff = p.opposing_lateral_cutoff_m
    return opposing & road & (lateral > cutoff)


def interacting_pairs(
    frame: Frame, params: NeighborParams | None = None, reference: bool = False
) -> PairIndex:
    """Ordered pairs (ego i, other j), both orders of every interacting pair, sorted by (i, j).

    The default is the compiled grid search of ``risknet.fast``; ``reference=True``
    uses the KD-tree version below, which the tests check against brute force.
    """
    p = params or NeighborParams()
    if not reference:
        from risknet.fast import grid_pairs

        return grid_pairs(frame, p)
    return _reference_pairs(frame, p)


def _reference_pairs(frame: Frame, p: NeighborParams) -> PairIndex:
    unordered = _unordered_within_radius(frame, p.radius_m)
    a, b = unordered[:, 0], unordered[:, 1]
    if p.opposing_lateral_cutoff_m is not None and a.size:
        keep = ~_opposing_separated(frame, a, b, p)
        a, b = a[keep], b[keep]
    i = np.concatenate([a, b])
    j = np.concatenate([b, a])
    order = np.lexsort((j, i))
    return PairIndex(i[order].astype(np.int32), j[order].astype(np.int32))
