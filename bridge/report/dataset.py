"""The dataset side of a report: which runs are event runs, which are their controls,
and reading one run's rows of a table at a time.

A *control* of an event run is a completed run of the same family, scenario
parameters and seed with no events, scored alike (step length, engine
parameters, forecast, SUMO options): the same demand, so until the event's
first command the same traffic, and the same measures. Tables are read through ``pyarrow.dataset``
with a filter on the run's hive partition, so a report holds one run's rows
at a time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds

from bridge.report.errors import ReportError
from bridge.store.runs import RunsFileError, readable_runs

_PARTITIONING = ds.partitioning(
    pa.schema([("scenario", pa.string()), ("run", pa.string())]), flavor="hive"
)


@dataclass(frozen=True)
class RunInfo:
    run_id: str
    scenario: str
    params: str  # canonical JSON
    seed: int
    step_length_s: float
    sim_time_s: float
    agent_steps: int
    event_kinds: tuple[str, ...]
    # how the run was scored (step length, engine parameters, forecast, SUMO options):
    # a control scored otherwise is no reference (a control without --forecast has
    # no risk_forecast at all)
    scoring: str = ""
    pairs_scored: int | None = None

    @property
    def match_key(self) -> tuple:
        return (self.scenario, self.params, self.seed, self.scoring)


@dataclass
class Dataset:
    root: Path
    event_runs: list[RunInfo]
    control_runs: list[RunInfo]
    controls_of: dict[str, list[str]]  # event run id -> its control run ids
    unmatched: list[str]  # event runs without a control
    pair_columns: set[str]
    _tables: dict[str, ds.Dataset | None] = field(default_factory=dict, repr=False)

    def table(self, name: str) -> ds.Dataset | None:
        if name not in self._tables:
            folder = self.root / name
            self._tables[name] = (
                ds.dataset(folder, format="parquet", partitioning=_PARTITIONING)
                if folder.is_dir()
                else None
            )
        return self._tables[name]

    def read(
        self, name: str, run: RunInfo, columns: list[str], where: pc.Expression | None = None
    ) -> pa.Table | None:
        """One run's rows of table ``name`` (None if the dataset has no such table)."""
        table = self.table(name)
        if table is None:
            return None
        present = [c for c in columns if c in table.schema.names]
        only = (pc.field("scenario") == run.scenario) & (pc.field("run") == run.run_id)
        if where is not None:
            only = only & where
        return table.to_table(columns=present, filter=only)

    def check_complete(self, run: RunInfo) -> None:
        """Refuse a run whose pairs rows are not all there (a part file deleted or
        moved): its hours would count with too few alarms in them."""
        table = self.table("pairs")
        if run.pairs_scored is None or table is None:
            return
        only = (pc.field("scenario") == run.scenario) & (pc.field("run") == run.run_id)
        found = table.count_rows(filter=only)
        if found != run.pairs_scored:
            raise ReportError(
                f"{self.root}: run {run.run_id}: pairs/ holds {found:,} of the "
                f"{run.pairs_scored:,} rows runs.parquet says it scored (a part file "
                "deleted or moved?); restore them or remove the run's row"
            )


def _canonical(params: str | None) -> str:
    try:
        return json.dumps(json.loads(params or "{}"), sort_keys=True)
    except ValueError:
        return params or ""


def _scoring(row: dict) -> str:
    return json.dumps(
        {
            "step_length_s": float(row["step_length_s"]),
            "engine": _canonical(row.get("engine_config")),
            "forecast": row.get("forecast") or "",
            "sumo_args": row.get("sumo_args") or "",
        },
        sort_keys=True,
    )


def _kinds(events: str | None) -> tuple[str, ...]:
    try:
        return tuple(str(e.get("kind")) for e in json.loads(events or "[]"))
    except (ValueError, AttributeError):
        return ()


def open_dataset(root: str | Path) -> Dataset:
    """The event runs of ``root`` and their controls. Raises ReportError when ``root``
    is not a dataset, has no completed event runs or none of them has a control."""
    root = Path(root)
    if not root.is_dir():
        raise ReportError(f"{root}: no such folder")
    if not (root / "runs.parquet").is_file() or not (root / "pairs").is_dir():
        raise ReportError(f"{root}: not a risknet dataset (no runs.parquet and pairs/ in it)")
    try:
        rows = readable_runs(root).to_pylist()
    except RunsFileError as exc:
        raise ReportError(str(exc)) from None
    runs = [
        RunInfo(
            run_id=r["run_id"],
            scenario=r["scenario"],
            params=_canonical(r["params"]),
            seed=int(r["seed"]),
            step_length_s=float(r["step_length_s"]),
            sim_time_s=float(r["sim_time_s"] or 0.0),
            agent_steps=int(r["agent_steps"] or 0),
            event_kinds=_kinds(r["events"]),
            scoring=_scoring(r),
            pairs_scored=None if r.get("pairs_scored") is None else int(r["pairs_scored"]),
        )
        for r in rows
        if r["status"] == "completed"
    ]
    runs.sort(key=lambda r: (r.scenario, r.seed, r.run_id))
    with_events = [r for r in runs if r.event_kinds]
    without = [r for r in runs if not r.event_kinds]
    if not with_events:
        raise ReportError(
            f"{root}: no completed runs with events (make an evaluation dataset with "
            "'risknet campaign examples/evaluation.toml')"
        )
    by_key: dict[tuple, list[str]] = {}
    for r in without:
        by_key.setdefault(r.match_key, []).append(r.run_id)
    controls_of = {r.run_id: by_key.get(r.match_key, []) for r in with_events}
    used = {c for ids in controls_of.values() for c in ids}
    if not used:
        raise ReportError(
            f"{root}: {len(with_events)} event runs but no control runs (completed runs "
            "of the same family, parameters and seed without events, scored alike: the "
            "same step length, engine parameters, forecast and SUMO options)"
        )
    pair_columns = set(ds.dataset(root / "pairs", format="parquet").schema.names)
    return Dataset(
        root=root,
        event_runs=with_events,
        control_runs=[r for r in without if r.run_id in used],
        controls_of=controls_of,
        unmatched=[r for r, ids in controls_of.items() if not ids],
        pair_columns=pair_columns,
    )


def codes(column: pa.ChunkedArray, vocabulary: np.ndarray) -> np.ndarray:
    """int64 codes into the sorted ``vocabulary`` of a (dictionary-encoded) string
    column, chunk by chunk (each part file has its own dictionary)."""
    out = []
    for chunk in column.chunks:
        if pa.types.is_dictionary(chunk.type):
            words = chunk.dictionary.to_numpy(zero_copy_only=False).astype(str)
            mapping = np.searchsorted(vocabulary, words)
            idx = chunk.indices.to_numpy(zero_copy_only=False)
            out.append(mapping[idx].astype(np.int64))
        else:
            words = chunk.to_numpy(zero_copy_only=False).astype(str)
            out.append(np.searchsorted(vocabulary, words).astype(np.int64))
    return np.concatenate(out) if out else np.empty(0, np.int64)


def words(*columns: pa.ChunkedArray) -> np.ndarray:
    """The sorted distinct strings of (dictionary-encoded) string columns."""
    parts = []
    for column in columns:
        for chunk in column.chunks:
            values = chunk.dictionary if pa.types.is_dictionary(chunk.type) else chunk
            parts.append(values.to_numpy(zero_copy_only=False).astype(str))
    return np.unique(np.concatenate(parts)) if parts else np.empty(0, str)
