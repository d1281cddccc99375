"""Where a dataset's files live, and how they are written so that readers never see
half a file.

    ROOT/runs.parquet                            one row per run
    ROOT/TABLE/scenario=S/run=R/part-K.parquet   hive partitions: agents, pairs,
                                                 collisions, events, encounters
    ROOT/_inputs/R/                              the run's generated demand, SUMO log

A file is written under a dot-prefixed temporary name and renamed once complete:
pyarrow.dataset skips dot files, DuckDB's and polars' ``**/*.parquet`` globs skip
``*.tmp``, so even a run killed with SIGKILL leaves a dataset that reads back.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pyarrow as pa

#: steps buffered per row group: a part file holds 4 of them, so a killed run
#: loses at most 4x this many steps (the part being written)
DEFAULT_FLUSH_STEPS = 200

RUNS_FILE = "runs.parquet"
#: the tables a run or a replay writes, each a folder of scenario=/run= partitions
TABLES = ("agents", "pairs", "collisions", "events", "encounters", "forecasts")
INPUTS_DIR = "_inputs"  # underscore: pyarrow.dataset and the *.parquet globs skip it


# A run id names a folder (``run=R``, ``_inputs/R``) and a Zenoh key chunk
# (``risknet/R/...``): no separators, wildcards or ``=``, and not hidden. Not a number
# or a date either: hive partitioning infers the type of ``run=R`` from its text
# (pyarrow reads ``run=007`` as the integer 7; polars ``run=1e3`` as 1000.0 and DuckDB
# and polars ``run=2026-01-15`` as a date), so the partition would no longer join with
# runs.parquet's string run_id.
_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_DATE = re.compile(r"\d{1,4}-\d{1,2}-\d{1,2}")
_BASED_INTEGER = re.compile(r"0[xXoObB][0-9A-Fa-f_]+")  # pyarrow and DuckDB read 0x1A as 26


def _reads_as_a_number_or_date(text: str) -> bool:
    if _DATE.fullmatch(text) or _BASED_INTEGER.fullmatch(text):
        return True
    if text.lower() in ("true", "false"):  # polars reads a boolean
        return True
    try:
        float(text)
    except ValueError:
        return False
    return True


def check_run_id(run_id: str) -> str:
    """``run_id`` if it can name a run, else ValueError with the rule."""
    if (
        not isinstance(run_id, str)
        or not _RUN_ID.fullmatch(run_id)
        or _reads_as_a_number_or_date(run_id)
    ):
        raise ValueError(
            f"run id {run_id!r}: use 1-128 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit, and not a number, a boolean or a date "
            "(readers would type the partition as one)"
        )
    return run_id


def unwritable_dir(path: Path) -> str | None:
    """Why an output folder could not be created or written (None: it can); creates
    nothing and leaves nothing behind."""
    import tempfile

    existing = path
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} exists and is not a folder"
    try:
        # A real write, not os.access: root passes access checks on read-only
        # mounts and pseudo file systems.
        tempfile.TemporaryDirectory(dir=existing, prefix=".risknet-probe-").cleanup()
    except OSError as exc:
        return f"cannot write in {existing} ({exc.strerror})"
    return None


def partition_dir(root: str | Path, table: str, scenario: str, run_id: str) -> Path:
    """The hive partition of one run in one table: ROOT/TABLE/scenario=S/run=R."""
    return Path(root) / table / f"scenario={scenario}" / f"run={run_id}"


def temporary_path(final: Path) -> Path:
    """The name a file is written under before it is renamed to ``final``."""
    return final.with_name(f".{final.name}.tmp")


def write_parquet_atomic(table: pa.Table, final: Path) -> None:
    """Write ``table`` to ``final`` (zstd), visible to readers only once complete."""
    import pyarrow.parquet as pq

    tmp = temporary_path(final)
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, final)


def clear_run(root: str | Path, scenario: str, run_id: str) -> list[Path]:
    """Remove what an earlier attempt of ``run_id`` left: its partition in every table
    and its ``_inputs`` folder (the Parquet sink refuses an existing partition)."""
    root = Path(root)
    removed = []
    if not root.is_dir():
        return removed
    for table in sorted(root.iterdir()):
        if not table.is_dir() or table.name.startswith("."):
            continue
        target = (
            table / run_id
            if table.name == INPUTS_DIR
            else partition_dir(root, table.name, scenario, run_id)
        )
        if target.exists():
            shutil.rmtree(target)
            removed.append(target)
    return removed
