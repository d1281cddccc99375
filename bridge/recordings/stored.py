"""One stored run read back for export: its row in runs.parquet and its agents."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.dataset as ds

from bridge.recordings.errors import RecordingError
from bridge.store.layout import partition_dir
from bridge.store.runs import RunsFileError, readable_runs

AGENT_COLUMNS = (
    "step", "time", "agent_id", "kind", "x", "y", "vx", "vy", "heading", "speed", "accel",
    "length", "width", "lane", "speed_limit", "leader_id", "leader_gap",
)  # fmt: skip


@dataclass
class StoredRun:
    run_id: str
    scenario: str
    params: dict
    step_length_s: float
    started_at: str
    agents: pd.DataFrame  # AGENT_COLUMNS, sorted by (step, agent_id); ids and lanes str


def read_stored_run(root: str | Path, run_id: str) -> StoredRun:
    root = Path(root)
    try:
        runs = readable_runs(root).to_pylist()
    except RunsFileError as exc:
        raise RecordingError(str(exc)) from None
    if not runs:
        raise RecordingError(f"{root}: no runs.parquet (expected a risknet dataset root)")
    row = next((r for r in runs if r["run_id"] == run_id), None)
    if row is None:
        known = ", ".join(r["run_id"] for r in runs[:5])
        raise RecordingError(
            f"{root}: no run {run_id!r} (runs: {known}{', ...' * (len(runs) > 5)})"
        )
    if row["status"] != "completed":
        raise RecordingError(
            f"{root / 'runs.parquet'}: run {run_id} is {row['status']}, not completed"
        )
    folder = partition_dir(root, "agents", row["scenario"], run_id)
    if not folder.is_dir():
        raise RecordingError(f"{folder}: missing (the run's agents table)")
    table = ds.dataset(folder, format="parquet").to_table(columns=list(AGENT_COLUMNS))
    agents = table.to_pandas()
    for name in ("agent_id", "kind", "lane", "leader_id"):
        agents[name] = agents[name].astype(str).replace({"nan": "", "None": ""})
    agents = agents.sort_values(["step", "agent_id"], kind="stable").reset_index(drop=True)
    if agents.empty:
        raise RecordingError(f"run {run_id} has no agents to export")
    try:
        params = json.loads(row["params"] or "{}")
    except json.JSONDecodeError:
        params = {}
    return StoredRun(
        run_id=run_id,
        scenario=row["scenario"],
        params=params,
        step_length_s=float(row["step_length_s"]),
        started_at=row["started_at"] or "",
        agents=agents,
    )


def frame_numbers(run: StoredRun) -> np.ndarray:
    """Each agent row's frame at the export's rate of 1 / step length: the run's time
    over its step. A SUMO run's steps are those already; a replay keeps the source's
    frame numbers as steps (5, 10, ... of a 25 Hz recording replayed at 0.2 s), which
    at 5 Hz would put every row five times later."""
    return np.rint(run.agents["time"].to_numpy() / run.step_length_s).astype(np.int64)


def track_numbers(agents: pd.DataFrame, first: int) -> np.ndarray:
    """Integer track ids ``first, first+1, ...`` in order of first appearance (then id)."""
    ids = agents["agent_id"].to_numpy(dtype=str)
    unique, first_row, inverse = np.unique(ids, return_index=True, return_inverse=True)
    rank = np.empty(unique.size, dtype=np.int64)
    rank[np.argsort(first_row, kind="stable")] = np.arange(unique.size)
    return rank[inverse.reshape(-1)] + first
