"""A stored run written as an inD/rounD recording (``NN_tracks.csv``, ``NN_tracksMeta.csv``,
``NN_recordingMeta.csv``, ``NN_background.png`` under ``OUT/data/``).

The run's own coordinates are kept (centres, y up, the network's frame; the UTM
origin is 0); heading in degrees in [0, 360); frame = the run's step, so frame
times equal the run's times; track ids 0, 1, ... in order of appearance
(``NN_risknetIds.csv`` maps them back); the class is the engine's kind
(car, truck, bus, motorcycle, bicycle, pedestrian). SUMO moves agents along their
heading, so lonVelocity is the speed and latVelocity 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bridge.recordings.drone import TRACKS_COLUMNS, TRACKS_META_COLUMNS
from bridge.recordings.stored import StoredRun, frame_numbers, track_numbers
from bridge.recordings.writing import write_recording

RECORDING_META_COLUMNS = (
    "recordingId", "locationId", "frameRate", "speedLimit", "weekday", "startTime", "duration",
    "numTracks", "numVehicles", "numVRUs", "latLocation", "lonLocation", "xUtmOrigin",
    "yUtmOrigin", "orthoPxToMeter",
)  # fmt: skip


def drone_tables(run: StoredRun, recording: int) -> dict[str, pd.DataFrame]:
    a = run.agents
    track = track_numbers(a, first=0)
    frame = frame_numbers(run)
    heading = a["heading"].to_numpy()
    accel, speed = a["accel"].to_numpy(), a["speed"].to_numpy()
    initial = pd.Series(frame).groupby(track).transform("min").to_numpy()
    cols = {
        "recordingId": np.full(len(a), recording),
        "trackId": track,
        "frame": frame,
        "trackLifetime": frame - initial,
        "xCenter": a["x"].to_numpy(),
        "yCenter": a["y"].to_numpy(),
        "heading": np.mod(np.rad2deg(heading), 360.0),
        "width": a["width"].to_numpy(),
        "length": a["length"].to_numpy(),
        "xVelocity": a["vx"].to_numpy(),
        "yVelocity": a["vy"].to_numpy(),
        "xAcceleration": accel * np.cos(heading),
        "yAcceleration": accel * np.sin(heading),
        "lonVelocity": speed,
        "latVelocity": np.zeros(len(a)),
        "lonAcceleration": accel,
        "latAcceleration": np.zeros(len(a)),
    }
    tracks = pd.DataFrame({name: cols[name] for name in TRACKS_COLUMNS})
    tracks = tracks.sort_values(["trackId", "frame"], kind="stable").reset_index(drop=True)
    g = tracks.assign(kind=a["kind"].to_numpy()[np.argsort(track, kind="stable")]).groupby(
        "trackId", sort=True
    )
    meta = pd.DataFrame(
        {
            "recordingId": recording,
            "trackId": g["trackId"].first(),
            "initialFrame": g["frame"].min(),
            "finalFrame": g["frame"].max(),
            "numFrames": g["frame"].size(),
            "width": g["width"].first(),
            "length": g["length"].first(),
            "class": g["kind"].first(),
        }
    ).reset_index(drop=True)[list(TRACKS_META_COLUMNS)]
    ids = pd.DataFrame({"trackId": track, "agent_id": a["agent_id"]}).drop_duplicates("trackId")
    return {
        "tracks": tracks,
        "tracksMeta": meta,
        "recordingMeta": _recording_meta(run, recording, tracks, meta),
        "risknetIds": ids.sort_values("trackId"),
    }


def _recording_meta(run: StoredRun, recording: int, tracks, meta) -> pd.DataFrame:
    rate = 1.0 / run.step_length_s
    limits = run.agents["speed_limit"].to_numpy()
    vru = meta["class"].isin(["pedestrian", "bicycle"])
    row = {
        "recordingId": recording,
        "locationId": 0,
        "frameRate": rate,
        "speedLimit": float(np.median(limits[np.isfinite(limits)]))
        if np.isfinite(limits).any()
        else -1.0,
        "weekday": "",
        "startTime": 0,
        "duration": float(tracks["frame"].max()) / rate,
        "numTracks": len(meta),
        "numVehicles": int((~vru).sum()),
        "numVRUs": int(vru.sum()),
        "latLocation": 0.0,
        "lonLocation": 0.0,
        "xUtmOrigin": 0.0,
        "yUtmOrigin": 0.0,
        "orthoPxToMeter": 0.1,
    }
    return pd.DataFrame([row])[list(RECORDING_META_COLUMNS)]


def write_drone(run: StoredRun, out: Path, recording: int) -> list[Path]:
    return write_recording(drone_tables(run, recording), out, recording, "background")
