"""The highD columns written from a stored run, worked out on paper (no SUMO needed)."""

from __future__ import annotations

import pandas as pd
import pytest

from bridge.recordings.highd_export import highd_tables
from bridge.recordings.stored import AGENT_COLUMNS, StoredRun


def _run() -> StoredRun:
    """One step: a 12 m truck (centre x = 6) 18 m behind a 4.5 m car, both moving +x."""
    rows = [
        {"step": 1, "time": 0.04, "agent_id": "truck", "kind": "truck", "x": 6.0, "y": -10.0,
         "vx": 30.0, "vy": 0.0, "heading": 0.0, "speed": 30.0, "accel": 0.0, "length": 12.0,
         "width": 2.5, "lane": "1", "speed_limit": 33.0, "leader_id": "car",
         "leader_gap": 18.0},
        {"step": 1, "time": 0.04, "agent_id": "car", "kind": "car", "x": 26.25, "y": -10.0,
         "vx": 28.0, "vy": 0.0, "heading": 0.0, "speed": 28.0, "accel": 0.0, "length": 4.5,
         "width": 1.8, "lane": "1", "speed_limit": 33.0, "leader_id": "",
         "leader_gap": float("nan")},
    ]  # fmt: skip
    agents = pd.DataFrame(rows)[list(AGENT_COLUMNS)]
    return StoredRun("r", "replay-highd", {}, 0.04, "2026-01-01T00:00:00", agents)


def test_dhw_thw_and_ttc_divide_the_same_corner_distance():
    tracks = highd_tables(_run(), 1)["tracks"].set_index("id")
    truck = tracks.loc[1]  # the truck appears first: track 1
    assert truck["precedingId"] == 2
    # moving +x: dhw = the 18 m bumper gap plus the follower's 12 m (rear to rear)
    assert truck["dhw"] == pytest.approx(30.0)
    assert truck["thw"] == pytest.approx(30.0 / 30.0)
    # highD's ttc divides dhw (not the gap) by the closing speed: 30 m / 2 m/s
    assert truck["ttc"] == pytest.approx(15.0)
    assert tracks.loc[2, ["dhw", "thw", "ttc"]].tolist() == [0.0, 0.0, 0.0]


def test_vehicle_counts_add_up_with_kinds_highd_does_not_have():
    # highD has Car and Truck only: the counts must still add up to numVehicles
    run = _run()
    extra = run.agents.copy()
    extra["agent_id"] = ["bus", "moto"]
    extra["kind"] = ["bus", "motorcycle"]
    extra["y"] = -14.0
    agents = pd.concat([run.agents, extra], ignore_index=True)
    tables = highd_tables(StoredRun("r", "replay-highd", {}, 0.04, run.started_at, agents), 1)
    meta = tables["recordingMeta"].iloc[0]
    assert meta["numVehicles"] == 4
    assert (meta["numCars"], meta["numTrucks"]) == (2, 2)  # car + motorcycle, truck + bus
    assert sorted(tables["tracksMeta"]["class"]) == ["Bus", "Car", "Motorcycle", "Truck"]
