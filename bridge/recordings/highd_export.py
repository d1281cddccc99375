"""A stored highway run written as a highD recording (``NN_tracks.csv``, ``NN_tracksMeta.csv``,
``NN_recordingMeta.csv`` and ``NN_highway.png`` under ``OUT/data/``, the layout that
lxd-io's ``Dataset`` reads).

Only the recorded segment is written (the highway family's ``record_area``; all
of a run without one), as highD records only its ~420 m. Coordinates are shifted
so that the segment starts at x = 0 and y (pointing down) is positive. Track ids
are 1, 2, ... in order of appearance; ``NN_risknetIds.csv`` maps them back. The
neighbour columns come from the lanes (left/right in the driving direction, the
same carriageway); ``dhw``/``thw``/``ttc`` follow this project's reading of highD
(``bridge.recordings.highd.dhw_beyond_gap``): dhw = bumper gap + the reference
length, thw = dhw / |xVelocity|, ttc = dhw / closing speed (as in the published
rows: the same distance as dhw, not the bumper gap), 0 where undefined.
"""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd

import sumo_scenarios
from bridge.recordings.highd import (
    RECORDING_META_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    dhw_beyond_gap,
)
from bridge.recordings.recording import find_rows
from bridge.recordings.stored import StoredRun, frame_numbers, track_numbers
from bridge.recordings.writing import write_recording

LANE_HALF_WIDTH_M = 1.75  # for the lane markings of a carriageway with one lane


def segment(run: StoredRun) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) [m] of what is written."""
    a = run.agents
    area = None
    if run.scenario in sumo_scenarios.FAMILIES:
        area = sumo_scenarios.FAMILIES[run.scenario].record_area(run.params)
    if area is None:
        half_l = 0.5 * a["length"].max()
        return (a.x.min() - half_l, a.x.max() + half_l, a.y.min() - 5.0, a.y.max() + 5.0)
    return tuple(float(v) for v in area)


def highd_tables(run: StoredRun, recording: int) -> dict[str, pd.DataFrame]:
    x0, x1, y0, y1 = segment(run)
    a = run.agents
    mask = ((a.x >= x0) & (a.x <= x1) & (a.y >= y0) & (a.y <= y1)).to_numpy()
    a = a[mask].reset_index(drop=True)
    track = track_numbers(a, first=1)
    direction_of = _directions(a, track)
    direction = direction_of[track]
    lane_id = _lane_ids(a)
    length, width = a["length"].to_numpy(), a["width"].to_numpy()
    xc, yc = a["x"].to_numpy() - x0, y1 - a["y"].to_numpy()  # y down, from the top
    frame = frame_numbers(run)[mask]
    cols = {
        "frame": frame,
        "id": track,
        "x": xc - 0.5 * length,
        "y": yc - 0.5 * width,
        "width": length,
        "height": width,
        "xVelocity": a["vx"].to_numpy(),
        "yVelocity": -a["vy"].to_numpy(),
        "xAcceleration": a["accel"].to_numpy() * np.cos(a["heading"].to_numpy()),
        "yAcceleration": -a["accel"].to_numpy() * np.sin(a["heading"].to_numpy()),
        "frontSightDistance": np.where(direction == 2, (x1 - x0) - xc, xc),
        "backSightDistance": np.where(direction == 2, xc, (x1 - x0) - xc),
        "laneId": lane_id,
    }
    cols.update(_headways(a, frame, track, direction))
    cols.update(_neighbours(frame, track, direction, lane_id, xc, length))
    tracks = pd.DataFrame({name: cols[name] for name in TRACKS_COLUMNS})
    ids = pd.DataFrame({"id": track, "agent_id": a["agent_id"]}).drop_duplicates("id")
    meta = _tracks_meta(tracks, a["kind"].to_numpy(), direction)
    return {
        "tracks": tracks,
        "tracksMeta": meta,
        "recordingMeta": _recording_meta(run, recording, tracks, meta),
        "risknetIds": ids,
    }


def _directions(a: pd.DataFrame, track: np.ndarray) -> np.ndarray:
    """drivingDirection by track id: 1 = moving -x (upper lanes), 2 = moving +x."""
    mean_vx = np.bincount(track, weights=a["vx"].to_numpy()) / np.maximum(np.bincount(track), 1)
    return np.where(mean_vx < 0, 1, 2)


def _lane_ids(a: pd.DataFrame) -> np.ndarray:
    """highD-style lane numbers: 1, 2, ... from the top of the image (largest y);
    0 where an agent is on no lane."""
    lanes = a["lane"].to_numpy(dtype=str)
    unique, inverse = np.unique(lanes, return_inverse=True)
    mean_y = np.bincount(inverse, weights=a["y"].to_numpy()) / np.bincount(inverse)
    order = np.argsort(-mean_y, kind="stable")
    number = np.empty(unique.size, dtype=np.int64)
    number[order] = np.arange(1, unique.size + 1)
    number[unique == ""] = 0
    real = unique != ""
    if not real.all():  # renumber the real lanes without gaps
        number[real] = np.argsort(np.argsort(-mean_y[real])) + 1
    return number[inverse.reshape(-1)]


def _headways(a, frame, track, direction) -> dict[str, np.ndarray]:
    id_of = dict(zip(a["agent_id"], track, strict=False))
    leader_track = a["leader_id"].map(id_of).fillna(0).to_numpy(dtype=np.int64)
    row = find_rows(frame, track, frame, np.where(leader_track > 0, leader_track, -1))
    has = row >= 0
    r = np.maximum(row, 0)
    length = a["length"].to_numpy()
    vx = a["vx"].to_numpy()
    gap = a["leader_gap"].to_numpy()
    dhw = np.where(has, gap + dhw_beyond_gap(direction, length, length[r]), 0.0)
    speed = np.abs(vx)
    closing = speed - np.abs(vx[r])
    with np.errstate(divide="ignore", invalid="ignore"):
        thw = np.where(has & (speed > 0), dhw / speed, 0.0)
        # highD's ttc divides the same distance as its dhw (docs/recordings.md), not the gap
        ttc = np.where(has & (closing > 0), dhw / closing, 0.0)
    following = np.zeros(frame.size, dtype=np.int64)
    followers = np.flatnonzero(has)
    # the nearest follower of each leader (a leader can have more than one at a merge)
    by_gap = followers[np.lexsort((gap[followers], row[followers]))]
    first = by_gap[np.r_[True, np.diff(row[by_gap]) != 0]] if by_gap.size else by_gap
    following[row[first]] = track[first]
    return {
        "dhw": dhw,
        "thw": thw,
        "ttc": ttc,
        "precedingXVelocity": np.where(has, vx[r], 0.0),
        "precedingId": np.where(has, leader_track, 0),
        "followingId": following,
    }


def _neighbours(frame, track, direction, lane, xc, length) -> dict[str, np.ndarray]:
    """The six neighbour columns, per frame from an (N, N) comparison of lanes and x."""
    names = ("leftPrecedingId", "leftAlongsideId", "leftFollowingId",
             "rightPrecedingId", "rightAlongsideId", "rightFollowingId")  # fmt: skip
    out = {name: np.zeros(frame.size, dtype=np.int64) for name in names}
    bounds = np.flatnonzero(np.diff(frame)) + 1
    for a, b in zip(np.r_[0, bounds], np.r_[bounds, frame.size], strict=True):
        sign = np.where(direction[a:b] == 2, 1.0, -1.0)
        ahead = (xc[a:b][None, :] - xc[a:b][:, None]) * sign[:, None]
        overlap = np.abs(ahead) < 0.5 * (length[a:b][:, None] + length[a:b][None, :])
        same_way = direction[a:b][:, None] == direction[a:b][None, :]
        lanes = lane[a:b]
        # image y grows downwards: moving +x, the left lane has the smaller number
        for side, offset in (("left", -sign), ("right", sign)):
            next_lane = (lanes[None, :] == lanes[:, None] + offset[:, None]) & same_way
            next_lane &= lanes[:, None] > 0
            for name, mask, key in (
                ("Preceding", next_lane & ~overlap & (ahead > 0), ahead),
                ("Alongside", next_lane & overlap, np.abs(ahead)),
                ("Following", next_lane & ~overlap & (ahead < 0), -ahead),
            ):
                score = np.where(mask, key, np.inf)
                best = np.argmin(score, axis=1)
                found = np.isfinite(score[np.arange(b - a), best])
                out[f"{side}{name}Id"][a:b] = np.where(found, track[a:b][best], 0)
    return out


def _tracks_meta(tracks: pd.DataFrame, kind: np.ndarray, direction: np.ndarray) -> pd.DataFrame:
    t = tracks.assign(kind=kind, direction=direction)
    t["step_distance"] = t.groupby("id")["x"].diff().abs().fillna(0.0)

    def positive_min(series: pd.Series) -> float:
        values = series[series > 0]
        return float(values.min()) if len(values) else -1.0

    g = t.groupby("id", sort=True)
    meta = pd.DataFrame(
        {
            "id": g["id"].first(),
            "width": g["width"].first(),
            "height": g["height"].first(),
            "initialFrame": g["frame"].min(),
            "finalFrame": g["frame"].max(),
            "numFrames": g["frame"].size(),
            "class": g["kind"].first().map(lambda k: str(k).capitalize()),
            "drivingDirection": g["direction"].first(),
            "traveledDistance": g["step_distance"].sum(),
            "minXVelocity": g["xVelocity"].apply(lambda v: float(np.abs(v).min())),
            "maxXVelocity": g["xVelocity"].apply(lambda v: float(np.abs(v).max())),
            "meanXVelocity": g["xVelocity"].apply(lambda v: float(np.abs(v).mean())),
            "minDHW": g["dhw"].apply(positive_min),
            "minTHW": g["thw"].apply(positive_min),
            "minTTC": g["ttc"].apply(positive_min),
            "numLaneChanges": g["laneId"].apply(lambda v: int((np.diff(v.to_numpy()) != 0).sum())),
        }
    ).reset_index(drop=True)
    return meta[list(TRACKS_META_COLUMNS)]


def _markings(tracks: pd.DataFrame, direction: int) -> str:
    rows = tracks[tracks["laneId"] > 0]
    centre = (rows["y"] + 0.5 * rows["height"]).groupby(rows["laneId"]).mean()
    sign = rows.groupby("laneId")["xVelocity"].mean()
    lanes = [k for k in centre.index if (sign[k] < 0) == (direction == 1)]
    if not lanes:
        return ""
    y = np.sort(centre[lanes].to_numpy())
    half = np.diff(y).mean() / 2 if y.size > 1 else LANE_HALF_WIDTH_M
    edges = np.r_[y[0] - half, (y[1:] + y[:-1]) / 2, y[-1] + half]
    return ";".join(f"{v:.2f}" for v in edges)


def _recording_meta(run, recording: int, tracks, meta) -> pd.DataFrame:
    rate = 1.0 / run.step_length_s
    limits = run.agents["speed_limit"].to_numpy()
    limit = float(np.median(limits[np.isfinite(limits)])) if np.isfinite(limits).any() else -1.0
    started = _started(run.started_at)
    classes = meta["class"].str.lower()
    row = {
        "id": recording,
        "frameRate": rate,
        "locationId": 0,
        "speedLimit": limit,
        "month": started.strftime("%m.%Y"),
        "weekDay": started.strftime("%a"),
        "startTime": started.strftime("%H:%M"),
        "duration": float(tracks["frame"].max()) / rate,
        "totalDrivenDistance": float(meta["traveledDistance"].sum()),
        "totalDrivenTime": float(meta["numFrames"].sum()) / rate,
        "numVehicles": len(meta),
        # highD has cars and trucks only: numCars + numTrucks = numVehicles, so a bus
        # counts as a truck and anything else (a motorcycle) as a car
        "numCars": int((~classes.isin(("truck", "bus"))).sum()),
        "numTrucks": int(classes.isin(("truck", "bus")).sum()),
        "upperLaneMarkings": _markings(tracks, 1),
        "lowerLaneMarkings": _markings(tracks, 2),
    }
    return pd.DataFrame([row])[list(RECORDING_META_COLUMNS)]


def _started(text: str) -> datetime:
    try:
        return datetime.fromisoformat(text)
    except ValueError:
        return datetime(1970, 1, 1)


def write_highd(run: StoredRun, out: Path, recording: int) -> list[Path]:
    return write_recording(highd_tables(run, recording), out, recording, "highway")
