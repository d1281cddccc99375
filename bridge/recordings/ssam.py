"""FHWA SSAM trajectory files (``.trj``, format 3.0), written from a stored run.

The binary layout follows the SSAM file format description (v3.0) as SUMO's
``tools/traceExporter.py --trj-output`` writes it (sumolib.output.convert.trj),
native byte order: a FORMAT block (0, 'L'/'B', version 3.0 as float32, 1), a
DIMENSIONS block (1, units 1 = metric, scale 1.0, the bounding box as four int32),
then per time step a TIMESTEP block (2, time as float32) followed by one VEHICLE
block per agent (3, int32 id, int32 link, one byte lane, float32 front x, y,
rear x, y, length, width, speed, acceleration, front z, rear z).

As SUMO's writer: agents are numbered 0, 1, ... and links (SUMO edges: the lane id
without its ``_index``) likewise, in order of first appearance; the lane is the
lane index (capped at 9); agents within a step come in id order. Unlike it:
length and width are each agent's own (SUMO's uses one fixed size), the
acceleration is the run's (SUMO's differences the speed against the vehicle's
first speed), the bounding box is the agents' extent (SUMO's is the network's),
and steps without agents are not written. Time steps: SUMO labels a step's state
with the time the step began (its FCD and this trj: 0.0 for the first step), the
dataset with the time after it (0.1 s at 0.1 s steps); a SUMO run's steps are
written with SUMO's label, a replayed recording's with its own time. ``read_trj``
reads such a file back.
"""

from __future__ import annotations

import math
import struct
import sys
from pathlib import Path

import numpy as np

import sumo_scenarios
from bridge.recordings.errors import RecordingError
from bridge.recordings.stored import StoredRun, track_numbers
from bridge.recordings.writing import write_bytes

VEHICLE = np.dtype(
    [("tag", "u1"), ("id", "i4"), ("link", "i4"), ("lane", "u1"),
     ("front_x", "f4"), ("front_y", "f4"), ("rear_x", "f4"), ("rear_y", "f4"),
     ("length", "f4"), ("width", "f4"), ("speed", "f4"), ("accel", "f4"),
     ("front_z", "f4"), ("rear_z", "f4")]
)  # fmt: skip


def _links(lanes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(link number in order of first appearance, lane index <= 9) per row."""
    unique, inverse = np.unique(lanes, return_inverse=True)
    inverse = inverse.reshape(-1)
    # per distinct lane id (not per row): its edge and its index
    edge = np.array([lane.rsplit("_", 1)[0] if "_" in lane else lane for lane in unique])
    index = np.array([min(int(lane.rsplit("_", 1)[1]), 9) if _has_index(lane) else 0
                      for lane in unique], dtype=np.int64)  # fmt: skip
    edges, first_row, edge_inverse = np.unique(
        edge[inverse], return_index=True, return_inverse=True
    )
    rank = np.empty(edges.size, dtype=np.int64)
    rank[np.argsort(first_row, kind="stable")] = np.arange(edges.size)
    return rank[edge_inverse.reshape(-1)], index[inverse]


def _has_index(lane: str) -> bool:
    head, sep, tail = lane.rpartition("_")
    return bool(sep) and tail.isdigit()


def trj_bytes(run: StoredRun) -> bytes:
    a = run.agents  # sorted by (step, agent_id)
    n = len(a)
    vehicle_id = track_numbers(a, first=0)
    link, lane = _links(a["lane"].to_numpy(dtype=str))
    length, heading = a["length"].to_numpy(), a["heading"].to_numpy()
    c, s = np.cos(heading), np.sin(heading)
    front_x = a["x"].to_numpy() + 0.5 * length * c
    front_y = a["y"].to_numpy() + 0.5 * length * s
    records = np.zeros(n, dtype=VEHICLE)
    records["tag"] = 3
    records["id"], records["link"], records["lane"] = vehicle_id, link, lane
    records["front_x"], records["front_y"] = front_x, front_y
    records["rear_x"], records["rear_y"] = front_x - length * c, front_y - length * s
    records["length"], records["width"] = length, a["width"].to_numpy()
    records["speed"], records["accel"] = a["speed"].to_numpy(), a["accel"].to_numpy()
    endian = b"B" if sys.byteorder == "big" else b"L"
    x_all = np.r_[records["front_x"], records["rear_x"]]
    y_all = np.r_[records["front_y"], records["rear_y"]]
    box = (math.floor(x_all.min()), math.floor(y_all.min()),
           math.ceil(x_all.max()), math.ceil(y_all.max()))  # fmt: skip
    parts = [struct.pack("=ccfc", b"\x00", endian, 3.0, b"\x01")]
    parts.append(struct.pack("=ccf4i", b"\x01", b"\x01", 1.0, *box))
    steps = a["step"].to_numpy()
    # SUMO's label for a step is its begin time (see the module docstring)
    offset = run.step_length_s if run.scenario in sumo_scenarios.FAMILIES else 0.0
    times = a["time"].to_numpy() - offset
    bounds = np.flatnonzero(np.diff(steps)) + 1
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, n], strict=True):
        parts.append(struct.pack("=cf", b"\x02", times[lo]))
        parts.append(records[lo:hi].tobytes())
    return b"".join(parts)


def write_trj(run: StoredRun, path: Path) -> list[Path]:
    return [write_bytes(trj_bytes(run), Path(path))]


def read_trj(path: str | Path) -> dict:
    """``{"version", "box", "steps": [(time, records array)]}`` of a .trj file (as written
    here or by SUMO's traceExporter: native byte order, format 3.0)."""
    data = Path(path).read_bytes()
    version = struct.unpack_from("=f", data, 2)[0]
    box = struct.unpack_from("=4i", data, 7 + 6)  # after FORMAT (7 bytes) and 6 of DIMENSIONS
    offset = 7 + 22
    steps: list[tuple[float, np.ndarray]] = []
    while offset < len(data):
        tag = data[offset]
        if tag != 2:
            raise RecordingError(
                f"{path}: byte {offset}: expected a TIMESTEP block (tag 2), found tag {tag}"
            )
        time = struct.unpack_from("=f", data, offset + 1)[0]
        offset += 5
        count = 0
        while (
            offset + count * VEHICLE.itemsize < len(data)
            and data[offset + count * VEHICLE.itemsize] == 3
        ):
            count += 1
        steps.append((time, np.frombuffer(data, dtype=VEHICLE, count=count, offset=offset)))
        offset += count * VEHICLE.itemsize
    return {"version": version, "box": box, "steps": steps}
