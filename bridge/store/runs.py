"""``ROOT/runs.parquet``: one row per run, updated in place under a file lock.

A run's row is written with status ``running`` before its first step and
rewritten when it ends (``completed``, ``failed`` with the error text, or
``interrupted``). A run killed outright keeps ``running`` with no end time, so
readers can tell it did not complete. Every update rewrites the small file
under a temp name and renames it, holding ``ROOT/.runs.lock`` so that
processes finishing at the same time do not lose each other's rows.
"""

from __future__ import annotations

import fcntl
import os
import socket
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from bridge.store.layout import INPUTS_DIR, RUNS_FILE, write_parquet_atomic

STATUSES = ("running", "completed", "failed", "interrupted")


@dataclass
class RunRecord:
    run_id: str
    scenario: str
    params: str  # JSON of the resolved scenario parameters
    seed: int
    events: str  # JSON list of injected events (empty until events exist)
    duration_s: float
    step_length_s: float
    status: str
    started_at: str  # ISO 8601, UTC
    finished_at: str | None = None
    wall_time_s: float | None = None
    sim_time_s: float | None = None
    steps: int | None = None
    agents: int | None = None  # distinct agents that took part
    agents_by_kind: str | None = None  # JSON {kind: count}
    agent_steps: int | None = None
    pairs_scored: int | None = None
    collisions: int | None = None
    encounters: int | None = None  # rows of the run's encounters table
    teleports: int | None = None
    max_field: float | None = None
    error: str | None = None
    sumo_args: str = ""
    engine_config: str = "{}"  # JSON of EngineConfig
    net_hash: str = ""
    sumo_version: str = ""
    risknet_version: str = ""
    campaign: str | None = None  # name of the campaign the run belongs to (bridge.campaign)
    worker: str = field(default_factory=lambda: this_worker())  # "host:pid" of the run's process
    # the risk forecast's model ("learned", "cv", "ca"; "" for none), with the first 12
    # hex digits of the checkpoint's sha256 when one was given ("learned:3fa2...")
    forecast: str = ""


RUNS_SCHEMA = pa.schema(
    [
        ("run_id", pa.string()),
        ("scenario", pa.string()),
        ("params", pa.string()),
        ("seed", pa.int64()),
        ("events", pa.string()),
        ("duration_s", pa.float64()),
        ("step_length_s", pa.float64()),
        ("status", pa.string()),
        ("started_at", pa.string()),
        ("finished_at", pa.string()),
        ("wall_time_s", pa.float64()),
        ("sim_time_s", pa.float64()),
        ("steps", pa.int64()),
        ("agents", pa.int64()),
        ("agents_by_kind", pa.string()),
        ("agent_steps", pa.int64()),
        ("pairs_scored", pa.int64()),
        ("collisions", pa.int64()),
        ("encounters", pa.int64()),
        ("teleports", pa.int64()),
        ("max_field", pa.float64()),
        ("error", pa.string()),
        ("sumo_args", pa.string()),
        ("engine_config", pa.string()),
        ("net_hash", pa.string()),
        ("sumo_version", pa.string()),
        ("risknet_version", pa.string()),
        ("campaign", pa.string()),
        ("worker", pa.string()),
        ("forecast", pa.string()),
    ]
)
assert RUNS_SCHEMA.names == [f.name for f in fields(RunRecord)]


def this_worker() -> str:
    """``host:pid`` of this process: which worker of a campaign or a cluster ran a run."""
    return f"{socket.gethostname()}:{os.getpid()}"


@contextmanager
def _locked(root: Path):
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".runs.lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


class RunsFileError(ValueError):
    """A ``runs.parquet`` that cannot be read (one line): every run and replay writes
    its row there, so none starts on such a dataset."""


def read_runs(root: str | Path) -> pa.Table:
    path = Path(root) / RUNS_FILE
    if not path.exists():
        return RUNS_SCHEMA.empty_table()
    # one file: ParquetFile, not read_table, which would load pyarrow.dataset into a
    # run's process (bridge.store.pyarrow_setup)
    return pq.ParquetFile(path).read()


def readable_runs(root: str | Path) -> pa.Table:
    """:func:`read_runs`, a file that cannot be read raised as :class:`RunsFileError`."""
    try:
        return read_runs(root)
    except (OSError, pa.ArrowException) as exc:
        path = Path(root) / RUNS_FILE
        raise RunsFileError(f"{path}: cannot read it ({' '.join(str(exc).split())})") from None


def stored_run(root: str | Path, run_id: str) -> Path | None:
    """What the dataset at ``root`` already holds of ``run_id`` (its row in
    ``runs.parquet``, its inputs, or its partition in any table under any scenario),
    or None: a new run under that id would overwrite it. A ``runs.parquet`` that
    cannot be read raises :class:`RunsFileError`: the run could not write its row."""
    root = Path(root)
    inputs = root / INPUTS_DIR / run_id
    if inputs.exists():
        return inputs
    if not root.is_dir():
        return None
    if (root / RUNS_FILE).is_file():
        if run_id in readable_runs(root).column("run_id").to_pylist():
            return root / RUNS_FILE
    for table in sorted(root.iterdir()):
        if table.is_dir() and not table.name.startswith((".", "_")):
            for found in sorted(table.glob(f"scenario=*/run={run_id}")):
                return found
    return None


def remove_run(root: str | Path, run_id: str) -> bool:
    """Drop the run's row (True if there was one), before its data is cleared for a
    redo: a row left ``completed`` over cleared data would be skipped for good."""
    root = Path(root)
    if not (root / RUNS_FILE).exists():
        return False
    with _locked(root):
        rows = read_runs(root).to_pylist()
        kept = [r for r in rows if r["run_id"] != run_id]
        if len(kept) == len(rows):
            return False
        write_parquet_atomic(pa.Table.from_pylist(kept, schema=RUNS_SCHEMA), root / RUNS_FILE)
    return True


def upsert_run(root: str | Path, record: RunRecord) -> None:
    """Insert the run's row, or replace the row with the same run_id."""
    if record.status not in STATUSES:
        raise ValueError(f"unknown run status {record.status!r}")
    root = Path(root)
    with _locked(root):
        rows = [r for r in read_runs(root).to_pylist() if r["run_id"] != record.run_id]
        rows.append(asdict(record))
        table = pa.Table.from_pylist(rows, schema=RUNS_SCHEMA)
        write_parquet_atomic(table, root / RUNS_FILE)
