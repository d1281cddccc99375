"""The engine's ``thw``/``ttc`` against highD's own ``thw``/``ttc``/``dhw``, pair by pair.

For every replayed step and every vehicle whose ``precedingId`` is present, the
row of the recording is joined with the replayed pair (follower as ego, leader as
other). Definitions (docs/recordings.md):

- ours: gap = bumper gap (follower's front to leader's rear), thw = gap / speed,
  ttc = gap / (speed_f - speed_l) when closing, +inf otherwise;
- highD's ``dhw`` is read as the distance between the same corner of both boxes
  (``highd.dhw_beyond_gap``), so ``dhw - gap`` is one vehicle's length and highD's
  ``thw`` = dhw / |xVelocity| is larger than ours by that length over the speed;
  its ``ttc`` divides the same ``dhw`` by the closing speed (as the published rows
  show, docs/recordings.md), larger than ours by that length over the closing speed.
  The ``*_same_gap_s`` figures redo highD's division with the gap converted.

Which reading of ``dhw`` fits a recording is measured, not assumed: for each
pair the distance between the boxes (from the positions) is compared with
``dhw`` under three readings (bumper gap, same corner, centre to centre), and the
share of pairs each one fits within ``TOLERANCE_M`` is reported.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.dataset as ds

from bridge.recordings.highd import dhw_beyond_gap
from bridge.recordings.recording import Recording, find_rows
from bridge.store.layout import partition_dir

TOLERANCE_M = 0.1


def _stats(diff: np.ndarray) -> dict:
    diff = diff[np.isfinite(diff)]
    if diff.size == 0:
        return {"n": 0}
    a = np.abs(diff)
    return {
        "n": int(diff.size),
        "median_abs": float(np.median(a)),
        "p95_abs": float(np.quantile(a, 0.95)),
        "max_abs": float(a.max()),
    }


def compare_highd(rec: Recording, own: dict, root, scenario: str, run_id: str) -> dict:
    """The comparison as a dict of figures (see the module docstring)."""
    folder = partition_dir(Path(root), "pairs", scenario, run_id)
    pairs = (
        ds.dataset(folder, format="parquet")
        .to_table(columns=["step", "ego_id", "other_id", "thw", "ttc"])
        .to_pandas()
    )
    pairs = pairs[np.isfinite(pairs["thw"].to_numpy(dtype=np.float64))]
    leader = rec.leader if rec.leader is not None else np.full(rec.rows, -1, dtype=np.int64)
    ego = pairs["ego_id"].astype(str).astype(np.int64).to_numpy()
    other = pairs["other_id"].astype(str).astype(np.int64).to_numpy()
    row = find_rows(rec.frame, rec.track, pairs["step"].to_numpy(dtype=np.int64), ego)
    follows = (row >= 0) & (leader[np.maximum(row, 0)] == other)
    row = row[follows]
    ours_thw = pairs["thw"].to_numpy(dtype=np.float64)[follows]
    ours_ttc = pairs["ttc"].to_numpy(dtype=np.float64)[follows]
    # both agents of a scored pair are in its frame: the leader's row exists
    lead_row = find_rows(rec.frame, rec.track, rec.frame[row], leader[row])
    length_f, length_l = rec.length[row], rec.length[lead_row]
    direction = own["drivingDirection"][row]
    reference = dhw_beyond_gap(direction, length_f, length_l)
    dhw, thw, ttc = own["dhw"][row], own["thw"][row], own["ttc"][row]
    speed = np.abs(own["xVelocity"][row])
    box_gap = np.abs(rec.x[lead_row] - rec.x[row]) - 0.5 * (length_f + length_l)
    has = dhw > 0
    readings = {
        "bumper gap": dhw - box_gap,
        "same corner (upper-left x)": dhw - box_gap - reference,
        "centre to centre": dhw - box_gap - 0.5 * (length_f + length_l),
    }
    closing = speed - np.abs(own["precedingXVelocity"][row])
    with np.errstate(divide="ignore", invalid="ignore"):
        thw_same_gap = (dhw - reference) / speed
        ttc_same_gap = (dhw - reference) / closing
    both_ttc = has & (ttc > 0) & np.isfinite(ours_ttc)
    with np.errstate(invalid="ignore"):  # inf - inf on rows the masks then leave out
        return {
            "pairs": int(row.size),
            "with_dhw": int(has.sum()),
            "dhw_reading_fits": {
                name: float(np.mean(np.abs(d[has]) <= TOLERANCE_M)) if has.any() else None
                for name, d in readings.items()
            },
            "thw_ours_minus_highd_s": _stats((ours_thw - thw)[has & (thw > 0)]),
            "thw_ours_minus_highd_same_gap_s": _stats((ours_thw - thw_same_gap)[has & (speed > 0)]),
            "ttc_ours_minus_highd_s": _stats((ours_ttc - ttc)[both_ttc]),
            "ttc_ours_minus_highd_same_gap_s": _stats((ours_ttc - ttc_same_gap)[both_ttc]),
            "ttc_defined_ours_not_highd": int((has & (ttc <= 0) & np.isfinite(ours_ttc)).sum()),
            "ttc_defined_highd_not_ours": int((has & (ttc > 0) & ~np.isfinite(ours_ttc)).sum()),
        }
