"""Shared helpers for tests that run the real `risknet` command."""

import os
import subprocess
import sys

import pyarrow.dataset as ds


def risknet(*args, env=None, timeout=300, check=True):
    """Run `python -m bridge.cli ARGS` in a fresh process (libsumo: one simulation per process)."""
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"risknet {args} exited {proc.returncode}:\n{proc.stderr}")
    return proc


def read_table(root, table):
    return ds.dataset(root / table, format="parquet", partitioning="hive").to_table()
