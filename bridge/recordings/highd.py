"""highD (leveLXData) recordings: read into a :class:`Recording`.

The published layout (checked against lxd-io 0.4 and the highD format
description, docs/recordings.md): ``x, y`` is the upper-left corner of the
bounding box in image-aligned axes with y pointing down, ``width`` is the box's
extent along x (the vehicle's length) and ``height`` its width; frames start
at 1, ``frameRate`` is in recordingMeta (25 Hz); ``precedingId`` etc. are track
ids, 0 for none; ``dhw``/``thw``/``ttc`` are the dataset's own measures, 0
where undefined.

Conversion: centre = corner + half the box, y negated (y up); velocity and
acceleration y negated likewise; heading = the direction of the velocity (the
driving direction, 0 or pi, for a standing vehicle); accel = the acceleration
along the heading. The leader is ``precedingId``; its bumper gap comes from the
recording's ``dhw`` (:func:`dhw_beyond_gap`), from the boxes where ``dhw`` is 0.
"""

from __future__ import annotations

import numpy as np

from bridge.recordings.csvfiles import (
    checked_frame_rate,
    find_recording,
    meta_rows,
    one_row,
    read_table,
)
from bridge.recordings.errors import RecordingError, line_of
from bridge.recordings.kinds import fill_sizes, kinds_of_classes
from bridge.recordings.recording import Recording, find_rows, sort_by_frame

TRACKS_COLUMNS = (
    "frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration",
    "yAcceleration", "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
    "precedingXVelocity", "precedingId", "followingId", "leftPrecedingId", "leftAlongsideId",
    "leftFollowingId", "rightPrecedingId", "rightAlongsideId", "rightFollowingId", "laneId",
)  # fmt: skip
TRACKS_META_COLUMNS = (
    "id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class",
    "drivingDirection", "traveledDistance", "minXVelocity", "maxXVelocity", "meanXVelocity",
    "minDHW", "minTHW", "minTTC", "numLaneChanges",
)  # fmt: skip
RECORDING_META_COLUMNS = (
    "id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime", "duration",
    "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars", "numTrucks",
    "upperLaneMarkings", "lowerLaneMarkings",
)  # fmt: skip


_NUMERIC_TRACKS = TRACKS_COLUMNS
_NUMERIC_META = tuple(c for c in TRACKS_META_COLUMNS if c != "class")
# ids, frame numbers and lane numbers: refused unless whole
_WHOLE_TRACKS = ("frame", "id", "precedingId", "laneId")
_WHOLE_META = ("id", "drivingDirection")


def read_highd(path, recording: int | None = None) -> tuple[Recording, dict]:
    """The recording, and highD's own per-row columns (``dhw``, ``thw``, ``ttc``,
    ``precedingId``, ``xVelocity``, ``drivingDirection``) in the Recording's row order,
    for the comparison with the engine's measures."""
    files = find_recording(path, recording)
    meta = one_row(
        files.recording_meta,
        numeric=("id", "frameRate", "speedLimit", "duration"),
        text=("upperLaneMarkings", "lowerLaneMarkings"),
    )
    rate = checked_frame_rate(files.recording_meta, float(meta["frameRate"]))
    tracks_meta = read_table(
        files.tracks_meta, numeric=_NUMERIC_META, text=("class",), whole=_WHOLE_META
    )
    tracks = read_table(files.tracks, numeric=_NUMERIC_TRACKS, whole=_WHOLE_TRACKS)
    kind_by_row = kinds_of_classes(files.tracks_meta, tracks_meta["class"].to_numpy())
    direction_by_row = tracks_meta["drivingDirection"].to_numpy(dtype=np.int64)
    odd = np.flatnonzero((direction_by_row != 1) & (direction_by_row != 2))
    if odd.size:
        raise RecordingError(
            f"{files.tracks_meta}, line {line_of(files.tracks_meta, int(odd[0]))}: "
            "drivingDirection "
            f"{int(direction_by_row[odd[0]])} (expected 1, moving -x, or 2, moving +x)"
        )
    row_of = meta_rows(files, tracks, tracks_meta, "id")
    columns = _convert(tracks, kind_by_row[row_of], direction_by_row[row_of])
    columns = sort_by_frame(files.tracks, columns)
    own = {name: columns.pop(name) for name in list(columns) if name.startswith("highd_")}
    limit = float(meta["speedLimit"])
    rec = Recording(
        dataset="highd",
        recording_id=files.recording,
        frame_rate=rate,
        speed_limit=limit if limit > 0 else float("nan"),
        source={"tracks": str(files.tracks)},
        **columns,
    )
    return rec, {name.removeprefix("highd_"): values for name, values in own.items()}


def dhw_beyond_gap(direction, follower_length, leader_length) -> np.ndarray:
    """[m] What highD's ``dhw`` holds beyond the bumper gap, as this project reads ``dhw``.

    The reading: ``dhw`` is the distance between the same corner of the two boxes
    along x, the difference of the ``x`` columns (upper-left corners): rear to rear
    for drivingDirection 2 (moving +x), front to front for 1. So ``dhw`` = gap + the
    follower's length (direction 2) or the leader's (direction 1). The one place of
    this reading (the reader, the export and ``--compare`` use it); docs/recordings.md
    says what the sources say and how ``risknet replay --compare`` checks it on real
    data.
    """
    return np.where(np.asarray(direction) == 1, leader_length, follower_length)


def _convert(tracks, kind: np.ndarray, direction: np.ndarray) -> dict[str, np.ndarray]:
    col = {name: tracks[name].to_numpy(dtype=np.float64) for name in _NUMERIC_TRACKS}
    length, width = col["width"].copy(), col["height"].copy()
    fill_sizes(kind, length, width)
    x = col["x"] + 0.5 * length
    y = -(col["y"] + 0.5 * width)
    # y points down in highD; "0.0 -" and not a bare minus, so a lateral speed of 0 stays
    # +0.0: arctan2(-0.0, -30) is -pi, off the (-pi, pi] the other readers give
    vx, vy = col["xVelocity"], 0.0 - col["yVelocity"]
    ax, ay = col["xAcceleration"], 0.0 - col["yAcceleration"]
    moving = np.hypot(vx, vy) > 0
    heading = np.where(moving, np.arctan2(vy, vx), np.where(direction == 1, np.pi, 0.0))
    accel = ax * np.cos(heading) + ay * np.sin(heading)
    track = col["id"].astype(np.int64)
    frame = col["frame"].astype(np.int64)
    preceding = col["precedingId"].astype(np.int64)
    leader_gap = _gaps(track, frame, preceding, col["dhw"], x, length, direction)
    lane = col["laneId"].astype(np.int64)
    return {
        "frame": frame,
        "track": track,
        "kind": kind,
        "x": x,
        "y": y,
        "vx": vx,
        "vy": vy,
        "heading": heading,
        "accel": accel,
        "length": length,
        "width": width,
        "lane": np.where(lane > 0, lane.astype(str), "").astype(object),
        "leader": np.where(preceding > 0, preceding, -1),
        "leader_gap": leader_gap,
        "highd_dhw": col["dhw"],
        "highd_thw": col["thw"],
        "highd_ttc": col["ttc"],
        "highd_xVelocity": col["xVelocity"],
        "highd_precedingXVelocity": col["precedingXVelocity"],
        "highd_drivingDirection": direction.astype(np.int64),
    }


def _gaps(track, frame, preceding, dhw, x, length, direction) -> np.ndarray:
    """[m] bumper gap to the preceding vehicle: from dhw (:func:`dhw_beyond_gap`), or
    from the boxes where dhw is 0; NaN without a preceding vehicle in the same frame."""
    row = find_rows(frame, track, frame, np.where(preceding > 0, preceding, -1))
    leader_row = np.maximum(row, 0)
    from_dhw = dhw - dhw_beyond_gap(direction, length, length[leader_row])
    from_boxes = np.abs(x[leader_row] - x) - 0.5 * (length + length[leader_row])
    gap = np.where(dhw > 0, from_dhw, from_boxes)
    return np.where(row >= 0, gap, np.nan)
