"""Oriented-box geometry for event ground truth: 2-D gap and 2-D TTC of two agents.

Agents are rectangles centred at (x, y), ``length`` along the heading and
``width`` across it (the Frame's conventions). Both measures are exact for
rectangles moving at constant velocity without rotating:

- ``box_gap``: the smallest Euclidean distance between the two rectangles,
  0 when they touch or overlap.
- ``box_ttc``: the first time t >= 0 at which the rectangles touch when both
  keep their current velocity vectors (``inf`` if never, 0 if they already
  touch). The relative motion is a ray; it is clipped against the Minkowski
  sum of the two rectangles (a convex polygon), as Jiao's two-dimensional
  TTC does with corner-edge tests.

Why a third 2-D TTC beside ``risknet.baselines.ttc2d`` (vectorised over pairs)
and its compiled kernel in ``risknet.fast``: this one is the events' ground
truth, deliberately written apart from the measures it is used to judge (a
different method, Minkowski polygon clipping instead of corner-edge tests, for
one pair at a time), so that an error in the engine's TTC cannot hide in the
ground truth too. The tests hold the three to the same hand-computed cases.
"""

from __future__ import annotations

import math

import numpy as np


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """The 4 corners [4, 2] of one rectangle, counter-clockwise."""
    c, s = math.cos(heading), math.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    local = ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    return np.array([(x + c * u - s * v, y + s * u + c * v) for u, v in local])


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (monotone chain), counter-clockwise, no repeated point."""
    pts = sorted({(round(float(p[0]), 9), round(float(p[1]), 9)) for p in points})
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _minkowski_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hull of {p - q : p in A, q in B}; B touches A iff (its offset) lies inside."""
    return _hull((a[:, None, :] - b[None, :, :]).reshape(-1, 2))


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0 else min(1.0, max(0.0, float((p - a) @ ab) / denom))
    return float(np.hypot(*(a + t * ab - p)))


def _inside(poly: np.ndarray, p: np.ndarray) -> bool:
    n = len(poly)
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        if (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) < -1e-12:
            return False
    return True


def box_gap(a: dict, b: dict) -> float:
    """Smallest distance [m] between the boxes of agents ``a`` and ``b`` (dicts of Frame values)."""
    ca = box_corners(a["x"], a["y"], a["heading"], a["length"], a["width"])
    cb = box_corners(b["x"], b["y"], b["heading"], b["length"], b["width"])
    # B (translated by 0) touches A iff the origin lies in the Minkowski difference A - B.
    poly = _minkowski_difference(ca, cb)
    origin = np.zeros(2)
    if _inside(poly, origin):
        return 0.0
    n = len(poly)
    return min(_point_segment_distance(origin, poly[k], poly[(k + 1) % n]) for k in range(n))


def box_ttc(a: dict, b: dict) -> float:
    """2-D time to collision [s] of two boxes at constant velocity (``inf`` if never)."""
    ca = box_corners(a["x"], a["y"], a["heading"], a["length"], a["width"])
    cb = box_corners(b["x"], b["y"], b["heading"], b["length"], b["width"])
    poly = _minkowski_difference(ca, cb)
    # The boxes touch at time t iff (v_b - v_a) t lies in A - B.
    d = np.array([b["vx"] - a["vx"], b["vy"] - a["vy"]], dtype=float)
    # Cyrus-Beck clipping of the ray d t, t >= 0, against the convex polygon.
    t_enter, t_exit = 0.0, math.inf
    n = len(poly)
    for k in range(n):
        p0, p1 = poly[k], poly[(k + 1) % n]
        normal = np.array([p1[1] - p0[1], p0[0] - p1[0]])  # outward (counter-clockwise)
        num = float(normal @ p0)  # inside the edge's half-plane: normal . (d t - p0) <= 0
        den = float(normal @ d)
        if abs(den) < 1e-12:
            if num < -1e-9:
                return math.inf
        elif den > 0:
            t_exit = min(t_exit, num / den)
        else:
            t_enter = max(t_enter, num / den)
        if t_enter > t_exit:
            return math.inf
    return t_enter


def pair_minima(agents, a_id: str, b_id: str, t0: float, t1: float) -> dict:
    """Minimum box gap and 2-D TTC of agents ``a_id`` and ``b_id`` over [t0, t1].

    ``agents`` is an agents table (pandas DataFrame with the Frame columns).
    Only steps where both agents exist count; with none the minima are inf.
    """
    cols = ["time", "agent_id", "x", "y", "vx", "vy", "heading", "length", "width"]
    sel = agents[(agents["time"] >= t0 - 1e-9) & (agents["time"] <= t1 + 1e-9)]
    sel = sel[sel["agent_id"].astype(str).isin([a_id, b_id])][cols]
    gap, ttc, steps = math.inf, math.inf, 0
    gap_time = ttc_time = None
    for time, group in sel.groupby("time"):
        rows = {str(r["agent_id"]): r for r in group.to_dict("records")}
        if a_id not in rows or b_id not in rows:
            continue
        steps += 1
        g, c = box_gap(rows[a_id], rows[b_id]), box_ttc(rows[a_id], rows[b_id])
        if g < gap:
            gap, gap_time = g, float(time)
        if c < ttc:
            ttc, ttc_time = c, float(time)
    return {
        "min_gap": gap,
        "min_gap_time": gap_time,
        "min_ttc": ttc,
        "min_ttc_time": ttc_time,
        "steps": steps,
    }


__all__ = ["box_corners", "box_gap", "box_ttc", "pair_minima"]
