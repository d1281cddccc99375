"""Lane-based measures for follower/leader pairs: TTC (1-D), THW and DRAC.

As SUMO's SSM device defines them (docs/references.md): with the bumper-to-bumper
gap g from the follower's front to the leader's rear and the closing speed
dv = v_follower - v_leader along the lane,

- ``ttc`` [s] = g / dv when dv > 0, +inf when not closing;
- ``thw`` [s] = g / v_follower (+inf for a standing follower);
- ``drac`` [m/s^2] = dv^2 / (2 g) when closing, 0 otherwise.

All three are NaN for pairs that are not a follower and its leader (the
relation comes from the Frame's lane data, see ``risknet.leaders``), and for a
leader whose gap is unknown (a NaN ``leader_gap``: a client's frame); a pair
gets the same value in both orders. A gap <= 0 (bumpers touching or
overlapping) gives TTC 0 and DRAC +inf when closing.
"""

from __future__ import annotations

import numpy as np

from risknet.frame import Frame, PairIndex
from risknet.leaders import following_pairs, leaders
from risknet.measure_types import Column, Measure


def lane_measures(frame: Frame, pairs: PairIndex, config=None) -> dict[str, np.ndarray]:
    fp = following_pairs(frame, pairs)
    p = pairs.size
    ttc = np.full(p, np.nan)
    thw = np.full(p, np.nan)
    drac = np.full(p, np.nan)
    m = fp.mask
    if m.any():
        gap = np.maximum(fp.gap[m], 0.0)
        v_f = frame.speed[fp.follower[m]]
        closing = v_f - frame.speed[fp.leader[m]]
        with np.errstate(divide="ignore", invalid="ignore"):
            ttc[m] = np.where(closing > 0, gap / np.where(closing > 0, closing, 1.0), np.inf)
            thw[m] = np.where(v_f > 0, gap / np.where(v_f > 0, v_f, 1.0), np.inf)
            drac[m] = np.where(
                closing > 0,
                np.where(gap > 0, closing**2 / (2.0 * np.where(gap > 0, gap, 1.0)), np.inf),
                0.0,
            )
            # a leader without a known gap (a client's frame): no measure, as for TTC
            unknown = np.isnan(gap)
            for column in (ttc, thw, drac):
                column[np.flatnonzero(m)[unknown]] = np.nan
    return {"ttc": ttc, "thw": thw, "drac": drac}


def lane_fast(frame: Frame, pairs: PairIndex, config) -> dict[str, np.ndarray]:
    from risknet import fast  # numba compiles or loads its cache on first use

    return fast.lane_columns(frame, pairs, leaders(frame))


MEASURE = Measure(
    name="lane",
    columns=(
        Column("ttc", "s", False, "1-D time to collision, follower/leader on a lane (SSM)"),
        Column("thw", "s", False, "time headway: gap / follower speed"),
        Column("drac", "m/s^2", True, "deceleration rate to avoid the crash: dv^2 / 2 gap"),
    ),
    compute=lane_measures,
    fast=lane_fast,
)
