"""Small recordings written in the exact published layouts (no real data is available).

``write_highd`` lays out a straight two-lane carriageway in highD's terms (upper-left
box corners, image y down, frames from 1, 25 Hz) and fills ``dhw``/``thw``/``ttc``
as this project reads them (same corner to same corner, docs/recordings.md), so
the expected values can be worked out on paper.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bridge.recordings.highd import RECORDING_META_COLUMNS, TRACKS_COLUMNS, TRACKS_META_COLUMNS

RATE = 25.0


def highd_vehicles(n_frames: int, seed: int = 0, count: int = 2) -> list[dict]:
    """``count`` vehicles moving +x (drivingDirection 2) in lane 3, each 30 m behind the
    next; the first one is the follower of the second, and so on. Speeds from the seed."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        out.append(
            {
                "id": k + 1,
                "x0": 10.0 + 30.0 * k,
                "v": 30.0 - 2.0 * k + float(rng.uniform(-0.5, 0.5)) * (seed > 0),
                "length": 4.5 if k % 3 else 12.0,
                "width": 1.8 if k % 3 else 2.5,
                "class": "Car" if k % 3 else "Truck",
                "lane": 3,
                "y_top": 15.0,
                "frames": np.arange(1, n_frames + 1),
            }
        )
    return out


def highd_tables(vehicles: list[dict], recording: int = 1) -> dict[str, pd.DataFrame]:
    rows = []
    for k, v in enumerate(vehicles):
        t = (v["frames"] - 1) / RATE
        x = v["x0"] + v["v"] * t  # upper-left corner = rear bumper when moving +x
        lead = vehicles[k + 1] if k + 1 < len(vehicles) else None
        for f, xi, ti in zip(v["frames"], x, t, strict=True):
            row = dict.fromkeys(TRACKS_COLUMNS, 0.0)
            row.update(frame=int(f), id=v["id"], x=xi, y=v["y_top"] - v["width"] / 2,
                       width=v["length"], height=v["width"], xVelocity=v["v"],
                       laneId=v["lane"], frontSightDistance=400 - xi,
                       backSightDistance=xi)  # fmt: skip
            if lead is not None:
                x_lead = lead["x0"] + lead["v"] * ti
                dhw = x_lead - xi  # rear to rear
                closing = v["v"] - lead["v"]
                # highD's ttc divides dhw itself, not the bumper gap (docs/recordings.md)
                row.update(dhw=dhw, thw=dhw / v["v"], ttc=dhw / closing if closing > 0 else 0.0,
                           precedingId=lead["id"], precedingXVelocity=lead["v"])  # fmt: skip
            if k > 0:
                row["followingId"] = vehicles[k - 1]["id"]
            rows.append(row)
    tracks = pd.DataFrame(rows)[list(TRACKS_COLUMNS)]
    meta = pd.DataFrame(
        [
            {
                "id": v["id"], "width": v["length"], "height": v["width"],
                "initialFrame": int(v["frames"][0]), "finalFrame": int(v["frames"][-1]),
                "numFrames": len(v["frames"]), "class": v["class"], "drivingDirection": 2,
                "traveledDistance": v["v"] * (len(v["frames"]) - 1) / RATE,
                "minXVelocity": v["v"], "maxXVelocity": v["v"], "meanXVelocity": v["v"],
                "minDHW": -1, "minTHW": -1, "minTTC": -1, "numLaneChanges": 0,
            }
            for v in vehicles
        ]
    )[list(TRACKS_META_COLUMNS)]  # fmt: skip
    n_frames = int(max(v["frames"][-1] for v in vehicles))
    rec = {
        "id": recording, "frameRate": RATE, "locationId": 1, "speedLimit": -1, "month": "09.2017",
        "weekDay": "Tue", "startTime": "08:38", "duration": n_frames / RATE,
        "totalDrivenDistance": 0.0, "totalDrivenTime": 0.0, "numVehicles": len(vehicles),
        "numCars": 0, "numTrucks": 0, "upperLaneMarkings": "8.5;12.1",
        "lowerLaneMarkings": "13.0;16.6;20.2",
    }  # fmt: skip
    return {
        "tracks": tracks,
        "tracksMeta": meta,
        "recordingMeta": pd.DataFrame([rec])[list(RECORDING_META_COLUMNS)],
    }


def write_highd(root: Path, vehicles: list[dict], recording: int = 1) -> Path:
    data = root / "data"
    data.mkdir(parents=True, exist_ok=True)
    for name, table in highd_tables(vehicles, recording).items():
        table.to_csv(data / f"{recording:02d}_{name}.csv", index=False)
    return root


def write_ind(root: Path, recording: int = 1, n_frames: int = 50) -> Path:
    """Two cars heading north (90 deg) one behind the other, 20 m apart centre to
    centre, and a pedestrian published with size 0 (as inD does), frames from 0."""
    data = root / "data"
    data.mkdir(parents=True, exist_ok=True)
    rows, t = [], np.arange(n_frames) / RATE
    tracks = [
        (0, 0.0, 10.0, 8.0, "car"),
        (1, 0.0, 30.0, 5.0, "car"),
        (2, 6.0, 0.0, 0.0, "pedestrian"),
    ]
    for track, x, y0, v, _ in tracks:
        for f in range(n_frames):
            rows.append({
                "recordingId": recording, "trackId": track, "frame": f, "trackLifetime": f,
                "xCenter": x, "yCenter": y0 + v * t[f], "heading": 90.0 if v else 0.0,
                "width": 1.8 if v else 0.0, "length": 4.5 if v else 0.0,
                "xVelocity": 0.0, "yVelocity": v, "xAcceleration": 0.0, "yAcceleration": 0.0,
                "lonVelocity": v, "latVelocity": 0.0, "lonAcceleration": 0.0,
                "latAcceleration": 0.0,
            })  # fmt: skip
    pd.DataFrame(rows).to_csv(data / f"{recording:02d}_tracks.csv", index=False)
    pd.DataFrame(
        [{"recordingId": recording, "trackId": tr, "initialFrame": 0, "finalFrame": n_frames - 1,
          "numFrames": n_frames, "width": 1.8 if v else 0.0, "length": 4.5 if v else 0.0,
          "class": c} for tr, _, _, v, c in tracks]
    ).to_csv(data / f"{recording:02d}_tracksMeta.csv", index=False)  # fmt: skip
    pd.DataFrame(
        [{"recordingId": recording, "locationId": 1, "frameRate": RATE, "speedLimit": 13.89,
          "weekday": "monday", "startTime": 8, "duration": n_frames / RATE, "numTracks": 3,
          "numVehicles": 2, "numVRUs": 1, "latLocation": 50.78, "lonLocation": 6.06,
          "xUtmOrigin": 293487.0, "yUtmOrigin": 5629711.0, "orthoPxToMeter": 0.0127}]
    ).to_csv(data / f"{recording:02d}_recordingMeta.csv", index=False)  # fmt: skip
    return root
