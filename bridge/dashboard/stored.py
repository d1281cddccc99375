"""A stored run for the dashboard's ``--data`` mode: any step's tables, from Parquet.

The Parquet sink writes a run's steps in order, a few hundred per row group,
so each row group's step statistics say where a step is: a step is read by
decoding the one row group that holds it (a few are cached, so the time
slider moves without reading a file again). The road is rebuilt from the
run's scenario and parameters (``runs.parquet``), the network being cached
by content hash like a run's.
"""

from __future__ import annotations

import bisect
import functools
import json
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from bridge.sim.network import NetworkError, net_shapes
from bridge.store.layout import RUNS_FILE, partition_dir
from bridge.store.runs import RunsFileError, read_runs, readable_runs


class StoredRunError(ValueError):
    """The folder is not a dataset, or the run is not in it (user input)."""


@dataclass(frozen=True)
class _RowGroup:
    path: Path
    index: int
    first_step: int
    last_step: int


def _row_groups(folder: Path) -> list[_RowGroup]:
    groups = []
    for path in sorted(folder.glob("part-*.parquet")):
        meta = pq.ParquetFile(path).metadata
        step_col = meta.schema.names.index("step")
        for k in range(meta.num_row_groups):
            stats = meta.row_group(k).column(step_col).statistics
            if stats is None or not stats.has_min_max:
                continue
            groups.append(_RowGroup(path, k, int(stats.min), int(stats.max)))
    return sorted(groups, key=lambda g: g.first_step)


def dataset_runs(root: Path) -> list[str]:
    if not (root / RUNS_FILE).is_file():
        return []
    return sorted(read_runs(root).column("run_id").to_pylist())


class StoredRun:
    """One run of a dataset root (``StoredRunError`` when it is not there)."""

    def __init__(self, root: str | Path, run_id: str | None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise StoredRunError(f"--data {self.root}: no such folder")
        if not (self.root / RUNS_FILE).is_file():
            raise StoredRunError(
                f"--data {self.root}: not a risknet dataset (no {RUNS_FILE}); "
                "give the --out folder of a run"
            )
        try:
            runs = readable_runs(self.root).to_pylist()
        except RunsFileError as exc:
            raise StoredRunError(f"--data {exc}") from None
        known = {r["run_id"]: r for r in runs}
        if run_id is None:
            if len(known) != 1:
                raise StoredRunError(
                    f"--data {self.root} holds {len(known)} runs; choose one with --run "
                    f"(e.g. {', '.join(sorted(known)[:3])})"
                )
            run_id = next(iter(known))
        if run_id not in known:
            sample = ", ".join(sorted(known)[:3]) or "none"
            raise StoredRunError(f"--run {run_id}: not in {self.root} (runs there: {sample})")
        self.run_id = run_id
        self.record = known[run_id]
        self.scenario = self.record["scenario"]
        self.step_length = float(self.record.get("step_length_s") or 0.1)
        self._groups = {
            table: _row_groups(partition_dir(self.root, table, self.scenario, run_id))
            for table in ("agents", "pairs")
        }
        if not self._groups["agents"]:
            raise StoredRunError(f"--run {run_id}: no agents stored in {self.root}")
        self._starts = {t: [g.first_step for g in gs] for t, gs in self._groups.items()}
        self.first_step = self._groups["agents"][0].first_step
        self.last_step = max(g.last_step for g in self._groups["agents"])

    def info(self) -> dict:
        return {
            "run_id": self.run_id,
            "scenario": self.scenario,
            "status": self.record.get("status"),
            "first_step": self.first_step,
            "last_step": self.last_step,
            "step_length": self.step_length,
        }

    @functools.lru_cache(maxsize=6)  # noqa: B019 (one StoredRun per dashboard process)
    def _read_group(self, group: _RowGroup) -> pa.Table:
        return pq.ParquetFile(group.path).read_row_group(group.index)

    def table_at(self, table: str, step: int) -> pa.Table:
        """The rows of ``table`` (agents or pairs) at ``step``; empty when none."""
        groups, starts = self._groups[table], self._starts[table]
        k = bisect.bisect_right(starts, step) - 1
        if k < 0 or groups[k].last_step < step:
            schema = self._read_group(groups[0]).schema if groups else pa.schema([])
            return schema.empty_table()
        rows = self._read_group(groups[k])
        return rows.filter(pc.equal(rows.column("step"), step))

    def pair_tables(self, ego: str, other: str, step: int, window_s: float) -> list[pa.Table]:
        """The rows of the ordered pair (ego, other) over ``window_s`` up to ``step``."""
        folder = partition_dir(self.root, "pairs", self.scenario, self.run_id)
        if not self._groups["pairs"]:
            return []
        first = step - int(round(window_s / self.step_length))
        dataset = ds.dataset(folder, format="parquet")
        selected = (
            (ds.field("step") >= first)
            & (ds.field("step") <= step)
            & (ds.field("ego_id") == ego)
            & (ds.field("other_id") == other)
        )
        return [dataset.to_table(filter=selected)]

    def network(self) -> dict:
        """The road of the run: its family's network with its parameters, rebuilt."""
        import sumo_scenarios

        try:
            params = json.loads(self.record.get("params") or "{}")
            net_file, net_hash = sumo_scenarios.build_network(self.scenario, params)
            shapes = net_shapes(net_file)
        except (sumo_scenarios.ScenarioError, NetworkError, ValueError, RuntimeError) as exc:
            raise LookupError(f"no road for {self.scenario}: {exc}") from None
        stored_hash = self.record.get("net_hash")
        shapes["matches_run"] = not stored_hash or stored_hash == net_hash
        return {"run_id": self.run_id, **shapes}
