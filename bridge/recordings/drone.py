"""inD, rounD and exiD (leveLXData) recordings: read into a :class:`Recording`.

The published layout (checked against lxd-io 0.4, docs/recordings.md):
``xCenter, yCenter`` are box centres in a local metric frame with y up,
``heading`` is in degrees, ``width`` is across and ``length`` along the
heading; frames start at 0; ``frameRate`` is in recordingMeta. Pedestrians and
bicycles may have width and length 0 (they get the kind's typical size,
``bridge.recordings.kinds``). exiD adds lanelet columns (semicolon lists); its
first ``laneletId`` becomes the agent's lane and ``leadId`` (where present, -1 for
none) its leader. Elsewhere the leader is the nearest agent ahead in the corridor
(``corridor_leaders``).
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
from bridge.recordings.errors import RecordingError
from bridge.recordings.formats import DRONE_DATASETS
from bridge.recordings.kinds import fill_sizes, kinds_of_classes
from bridge.recordings.recording import Recording, find_rows, sort_by_frame

TRACKS_COLUMNS = (
    "recordingId", "trackId", "frame", "trackLifetime", "xCenter", "yCenter", "heading", "width",
    "length", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration", "lonVelocity",
    "latVelocity", "lonAcceleration", "latAcceleration",
)  # fmt: skip
TRACKS_META_COLUMNS = (
    "recordingId", "trackId", "initialFrame", "finalFrame", "numFrames", "width", "length",
    "class",
)  # fmt: skip
RECORDING_META_REQUIRED = ("frameRate", "speedLimit")


def read_drone(path, dataset: str, recording: int | None = None) -> Recording:
    if dataset not in DRONE_DATASETS:
        raise RecordingError(
            f"unknown drone dataset {dataset!r}; expected one of {', '.join(DRONE_DATASETS)}"
        )
    files = find_recording(path, recording)
    meta = one_row(files.recording_meta, numeric=RECORDING_META_REQUIRED)
    rate = checked_frame_rate(files.recording_meta, float(meta["frameRate"]))
    numeric_meta = tuple(c for c in TRACKS_META_COLUMNS if c != "class")
    tracks_meta = read_table(
        files.tracks_meta, numeric=numeric_meta, text=("class",), whole=("trackId",)
    )
    text = ("laneletId",) if dataset == "exid" else ()
    tracks = read_table(
        files.tracks,
        numeric=TRACKS_COLUMNS,
        text=text,
        optional_numeric=("leadId",),
        whole=("trackId", "frame", "leadId"),
    )
    kinds = kinds_of_classes(files.tracks_meta, tracks_meta["class"].to_numpy())
    row_of = meta_rows(files, tracks, tracks_meta, "trackId")
    columns = sort_by_frame(files.tracks, _convert(tracks, kinds[row_of], dataset))
    limit = float(meta["speedLimit"])
    return Recording(
        dataset=dataset,
        recording_id=files.recording,
        frame_rate=rate,
        speed_limit=limit if limit > 0 else float("nan"),
        source={"tracks": str(files.tracks)},
        **columns,
    )


def _convert(tracks, kind: np.ndarray, dataset: str) -> dict[str, np.ndarray]:
    col = {name: tracks[name].to_numpy(dtype=np.float64) for name in TRACKS_COLUMNS}
    length, width = col["length"].copy(), col["width"].copy()
    fill_sizes(kind, length, width)
    heading = np.deg2rad(col["heading"])
    ax, ay = col["xAcceleration"], col["yAcceleration"]
    out = {
        "frame": col["frame"].astype(np.int64),
        "track": col["trackId"].astype(np.int64),
        "kind": kind,
        "x": col["xCenter"],
        "y": col["yCenter"],
        "vx": col["xVelocity"],
        "vy": col["yVelocity"],
        # wrapped to (-pi, pi]: the engine's convention for a heading read back
        "heading": np.arctan2(np.sin(heading), np.cos(heading)),
        "accel": ax * np.cos(heading) + ay * np.sin(heading),
        "length": length,
        "width": width,
        "lane": np.full(len(tracks), "", dtype=object),
    }
    if dataset == "exid":
        first = tracks["laneletId"].str.split(";").str[0].str.strip()
        out["lane"] = first.fillna("").to_numpy(dtype=object)
    if "leadId" in tracks.columns:
        lead = tracks["leadId"].to_numpy(dtype=np.float64).astype(np.int64)
        out["leader"] = np.where(lead >= 0, lead, -1)
        out["leader_gap"] = _lead_gaps(out, lead)
    return out


def _lead_gaps(col: dict[str, np.ndarray], lead: np.ndarray) -> np.ndarray:
    """[m] bumper gap to ``leadId`` along the follower's heading, NaN without one in the
    same frame."""
    row = find_rows(col["frame"], col["track"], col["frame"], lead)
    r = np.maximum(row, 0)
    dx, dy = col["x"][r] - col["x"], col["y"][r] - col["y"]
    along = dx * np.cos(col["heading"]) + dy * np.sin(col["heading"])
    gap = along - 0.5 * (col["length"] + col["length"][r])
    return np.where(row >= 0, gap, np.nan)
