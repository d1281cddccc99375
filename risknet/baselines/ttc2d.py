"""2-D time to collision of two oriented bounding boxes at constant velocity.

Following Jiao's two-dimensional TTC (docs/references.md): the boxes move at
their current velocities; the time to collision is the earliest time a corner
of one box, moving with the relative velocity, reaches an edge of the other,
taken over all 4 corners x 4 edges in both directions (32 ray/segment tests
per pair, vectorised over pairs). ``ttc_2d`` [s] is +inf when the boxes never
touch and 0 when they already overlap (separating-axis test).
"""

from __future__ import annotations

import numpy as np

from risknet.frame import Frame, PairIndex
from risknet.measure_types import Column, Measure

# Corners in order around the box: front-left, front-right, rear-right, rear-left.
_CORNER_SIGNS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners of oriented boxes, shape [P, 4, 2], in order around the box."""
    c, s = np.cos(heading), np.sin(heading)
    half_l = 0.5 * length[:, None] * _CORNER_SIGNS[None, :, 0]
    half_w = 0.5 * width[:, None] * _CORNER_SIGNS[None, :, 1]
    cx = x[:, None] + c[:, None] * half_l - s[:, None] * half_w
    cy = y[:, None] + s[:, None] * half_l + c[:, None] * half_w
    return np.stack([cx, cy], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for convex quadrilaterals [P, 4, 2]; True where they intersect."""
    overlap = np.ones(a.shape[0], dtype=bool)
    for box in (a, b):
        for k in range(2):  # two edge normals per rectangle
            nx = -(box[:, k + 1, 1] - box[:, k, 1])[:, None]
            ny = (box[:, k + 1, 0] - box[:, k, 0])[:, None]
            pa = a[:, :, 0] * nx + a[:, :, 1] * ny
            pb = b[:, :, 0] * nx + b[:, :, 1] * ny
            separated = (pa.max(axis=1) < pb.min(axis=1)) | (pb.max(axis=1) < pa.min(axis=1))
            overlap &= ~separated
    return overlap


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def first_hit(corners: np.ndarray, velocity: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Earliest t >= 0 when a corner moving with ``velocity`` [P, 2] meets an edge of ``box``."""
    start = box  # [P, 4, 2] edge k runs from corner k to corner k+1
    end = np.roll(box, -1, axis=1)
    ex = (end - start)[:, None, :, 0]  # [P, 1, 4]
    ey = (end - start)[:, None, :, 1]
    wx = velocity[:, None, None, 0]  # [P, 1, 1]
    wy = velocity[:, None, None, 1]
    # corner + w t = start + e s  ->  solve for t and s with 2-D cross products.
    dx = start[:, None, :, 0] - corners[:, :, None, 0]  # [P, 4 corners, 4 edges]
    dy = start[:, None, :, 1] - corners[:, :, None, 1]
    denom = _cross(wx, wy, ex, ey)
    parallel = np.abs(denom) < 1e-12
    safe = np.where(parallel, 1.0, denom)
    t = _cross(dx, dy, ex, ey) / safe
    s = _cross(dx, dy, wx, wy) / safe
    hit = ~parallel & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
    return np.where(hit, t, np.inf).min(axis=(1, 2))


def ttc_2d(frame: Frame, pairs: PairIndex, config=None) -> dict[str, np.ndarray]:
    i, j = pairs.i, pairs.j
    result = np.full(pairs.size, np.inf)
    if pairs.size == 0:
        return {"ttc_2d": result}
    # Most pairs can never touch: their circumscribed circles stay apart at
    # constant velocity. Only the rest get the 32 ray/edge tests.
    reach = 0.5 * (
        np.hypot(frame.length[i], frame.width[i]) + np.hypot(frame.length[j], frame.width[j])
    )
    dx, dy = frame.x[j] - frame.x[i], frame.y[j] - frame.y[i]
    wx, wy = frame.vx[i] - frame.vx[j], frame.vy[i] - frame.vy[j]
    w2 = wx * wx + wy * wy
    t_closest = np.maximum(0.0, (dx * wx + dy * wy) / np.where(w2 > 0, w2, 1.0))
    miss = np.hypot(dx - wx * t_closest, dy - wy * t_closest)
    k = np.flatnonzero(miss <= reach)
    if k.size == 0:
        return {"ttc_2d": result}
    ik, jk = i[k], j[k]
    box_i = box_corners(
        frame.x[ik], frame.y[ik], frame.heading[ik], frame.length[ik], frame.width[ik]
    )
    box_j = box_corners(
        frame.x[jk], frame.y[jk], frame.heading[jk], frame.length[jk], frame.width[jk]
    )
    rel = np.stack([wx[k], wy[k]], axis=-1)
    t = np.minimum(first_hit(box_i, rel, box_j), first_hit(box_j, -rel, box_i))
    result[k] = np.where(boxes_overlap(box_i, box_j), 0.0, t)
    return {"ttc_2d": result}


def ttc_2d_fast(frame: Frame, pairs: PairIndex, config) -> dict[str, np.ndarray]:
    from risknet import fast  # numba compiles or loads its cache on first use

    return fast.ttc2d_columns(frame, pairs)


MEASURE = Measure(
    name="ttc_2d",
    columns=(Column("ttc_2d", "s", False, "2-D TTC of the oriented boxes at constant velocity"),),
    compute=ttc_2d,
    fast=ttc_2d_fast,
)
