"""``risknet replay`` speed: a highD-sized recording (25 Hz, ~60 vehicles in view on a
420 m segment, 3 lanes per direction) read from its CSV files, scored every frame
and written to Parquet, on one core; the figure is recording seconds per wall second.

The recording is synthetic (highD itself is licensed): vehicles in each lane at a
constant spacing and the lane's speed, with a small speed wave so that gaps and
closing speeds change, written in the exact highD layout.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

SEGMENT_M = 420.0
RATE_HZ = 25.0
LANES = ((2, 1, 33.0), (3, 1, 28.0), (4, 1, 23.0), (6, 2, 24.0), (7, 2, 29.0), (8, 2, 34.0))
SPACING_M = 42.0  # 10 vehicles per lane in view: ~60 in all


def _lane_rows(lane: int, direction: int, speed: float, duration_s: float, first_id: int):
    frames = np.arange(1, int(duration_s * RATE_HZ) + 1)
    t = frames / RATE_HZ
    count = int((duration_s * speed + SEGMENT_M) / SPACING_M) + 1
    k = np.arange(count)
    # vehicle k's rear is k spacings behind the segment's start at t = 0 (some inside)
    along = speed * t[None, :] - SPACING_M * (k[:, None] - SEGMENT_M // SPACING_M)
    along += 0.5 * np.sin(0.3 * t[None, :] + k[:, None])  # the speed wave
    inside = (along >= 0) & (along <= SEGMENT_M)
    kk, ff = np.nonzero(inside)
    x = along[kk, ff] if direction == 2 else SEGMENT_M - along[kk, ff] - 4.5
    v = (speed + 0.15 * np.cos(0.3 * t[ff] + kk)) * (1 if direction == 2 else -1)
    ids = first_id + kk
    lead = np.where(kk > 0, ids - 1, 0)
    return pd.DataFrame(
        {"frame": frames[ff], "id": ids, "x": x, "y": 3.5 * lane, "width": 4.5, "height": 1.8,
         "xVelocity": v, "yVelocity": 0.0, "xAcceleration": 0.0, "yAcceleration": 0.0,
         "frontSightDistance": 0.0, "backSightDistance": 0.0,
         "dhw": np.where(lead > 0, SPACING_M, 0.0),
         "thw": np.where(lead > 0, SPACING_M / speed, 0.0), "ttc": 0.0,
         "precedingXVelocity": 0.0, "precedingId": lead, "followingId": 0, "leftPrecedingId": 0,
         "leftAlongsideId": 0, "leftFollowingId": 0, "rightPrecedingId": 0,
         "rightAlongsideId": 0, "rightFollowingId": 0, "laneId": lane}
    ), count  # fmt: skip


def write_recording(folder: Path, duration_s: float) -> float:
    """Write recording 01 under ``folder/data``; the mean number of vehicles in view."""
    from bridge.recordings.highd import RECORDING_META_COLUMNS, TRACKS_META_COLUMNS

    parts, next_id, direction_of = [], 1, {}
    for lane, direction, speed in LANES:
        rows, count = _lane_rows(lane, direction, speed, duration_s, next_id)
        direction_of.update(dict.fromkeys(range(next_id, next_id + count), direction))
        parts.append(rows)
        next_id += count
    tracks = pd.concat(parts).sort_values(["frame", "id"], kind="stable")
    ids = np.unique(tracks["id"])
    g = tracks.groupby("id")
    meta = pd.DataFrame({name: 0.0 for name in TRACKS_META_COLUMNS}, index=ids)
    meta["id"], meta["width"], meta["height"], meta["class"] = ids, 4.5, 1.8, "Car"
    meta["initialFrame"], meta["finalFrame"] = g["frame"].min(), g["frame"].max()
    meta["numFrames"] = g["frame"].size()
    meta["drivingDirection"] = [direction_of[i] for i in ids]
    rec = dict.fromkeys(RECORDING_META_COLUMNS, 0)
    rec.update(id=1, frameRate=RATE_HZ, speedLimit=-1, duration=duration_s,
               upperLaneMarkings="5.25;8.75;12.25;15.75",
               lowerLaneMarkings="19.25;22.75;26.25;29.75")  # fmt: skip
    data = folder / "data"
    data.mkdir(parents=True, exist_ok=True)
    tracks.to_csv(data / "01_tracks.csv", index=False)
    meta.to_csv(data / "01_tracksMeta.csv", index=False)
    pd.DataFrame([rec]).to_csv(data / "01_recordingMeta.csv", index=False)
    return float(tracks.groupby("frame").size().mean())


def _one_replay(folder: Path, out: Path) -> float:
    from bridge.recordings.highd import read_highd
    from bridge.recordings.replay import ReplaySpec, replay

    t0 = time.perf_counter()
    recording, _ = read_highd(folder)
    replay(ReplaySpec(recording=recording, out=out, run_id=f"bench-{out.name}"))
    return time.perf_counter() - t0


def replay_speed(duration_s: float = 60.0, repeats: int = 3) -> dict:
    """Median recording seconds per wall second of read + score + write, on one core."""
    cores = os.sched_getaffinity(0)
    with tempfile.TemporaryDirectory(prefix="risknet-bench-replay-") as tmp:
        root = Path(tmp)
        in_view = write_recording(root / "rec", duration_s)
        os.sched_setaffinity(0, {min(cores)})  # one core, the Parquet thread included
        try:
            _one_replay(root / "rec", root / "warm")  # compiled kernels loaded once
            walls = [_one_replay(root / "rec", root / f"out{k}") for k in range(repeats)]
        finally:
            os.sched_setaffinity(0, cores)
    wall = statistics.median(walls)
    return {
        "replay_recording_s": duration_s,
        "replay_vehicles_in_view": round(in_view, 1),
        "replay_wall_s": round(wall, 3),
        "replay_realtime_factor": round(duration_s / wall, 1),
        "replay_frames_per_s": round(duration_s * RATE_HZ / wall),
    }
