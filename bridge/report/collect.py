"""Reading a dataset for a report, one run at a time, into what the metrics need.

Two passes over the runs, each reading one run's rows and keeping only small
results:

1. event runs: per fired event, its actor-target pair's series around the
   event (``EventTrace``; the pairs rows are filtered to the event's agents
   as they are read);
2. control runs: per measure, the exact episode count at every threshold
   known beforehand and an ``EpisodeHistogram`` for all the others; per event
   kind, the most dangerous score of each negative window (one float32 per
   window, the only part that grows with the campaign, ~1/30 of its pair-steps).

The negative windows need each kind's median positive window, hence events
first. Both passes also keep the SSAM-style conflicts of the encounters table
and one run's field heat map.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from bridge.report.alarms import (
    EpisodeHistogram,
    PairSeries,
    count_episodes,
    join_steps,
    pair_key,
    pair_series,
    window_maxima,
)
from bridge.report.dataset import Dataset, RunInfo, codes, words
from bridge.report.measures import ReportMeasure, risk_scores

#: [s] how much of the actor-target series is kept before the start and after the end
TRACE_BEFORE_S = 5.0
TRACE_AFTER_S = 2.0
#: SSAM's default maximum TTC [s]: encounters whose minimum 2-D TTC is at most this
CONFLICT_TTC_S = 1.5
#: heat-map cells: about this many along the longer side, at least HEATMAP_MIN_CELL_M
HEATMAP_CELLS = 400
HEATMAP_MIN_CELL_M = 1.0

Progress = Callable[[int, int, str], None]
"""``progress(runs_done, runs_total, run_id)`` after each run is read."""


@dataclass
class EventTrace:
    """One fired event and its actor-target pair's series (unordered: both orders)."""

    kind: str
    scenario: str
    run_id: str
    event_id: str
    actor: str
    target: str
    start_time: float
    conflict_time: float
    end_time: float
    min_ttc: float  # NaN: never closing
    step_length_s: float
    time: np.ndarray
    step: np.ndarray
    risk: dict[str, np.ndarray]

    @property
    def window_s(self) -> float:
        """[s] length of the positive window [start, conflict], in whole steps."""
        return (round((self.conflict_time - self.start_time) / self.step_length_s) + 1) * (
            self.step_length_s
        )


@dataclass
class Heatmap:
    run_id: str
    scenario: str
    field_sum: np.ndarray  # [x bins, y bins] sum of the field [N] at pair midpoints
    presence: np.ndarray  # [x bins, y bins] agent-steps
    x_edges: np.ndarray
    y_edges: np.ndarray


@dataclass
class Collected:
    measures: list[ReportMeasure]
    fixed: dict[tuple[str, float], int]  # (measure, threshold) -> control episodes
    histograms: dict[str, EpisodeHistogram]
    traces: list[EventTrace] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)  # per kind
    window_s: dict[str, float] = field(default_factory=dict)  # per kind: median positive
    negatives: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    control_hours: float = 0.0
    control_agent_hours: float = 0.0
    event_runs: int = 0
    control_runs: int = 0
    conflicts: pd.DataFrame | None = None
    heatmap: Heatmap | None = None


_EVENT_COLUMNS = ["event_id", "event_index", "kind", "status", "start_time", "conflict_time",
                  "end_time", "actor", "target", "min_ttc"]  # fmt: skip
_ENCOUNTER_COLUMNS = ["conflict_type", "min_ttc", "min_ttc_2d", "pet"]


def _measure_columns(measures: list[ReportMeasure]) -> list[str]:
    return sorted({c for m in measures for c in m.columns})


def _series(table: pa.Table, measures: list[ReportMeasure]) -> tuple[PairSeries, np.ndarray]:
    """A run's pairs rows as unordered pair series; also the id vocabulary."""
    vocabulary = words(table.column("ego_id"), table.column("other_id"))
    columns = {c: table.column(c).to_numpy() for c in _measure_columns(measures)}
    series = pair_series(
        codes(table.column("ego_id"), vocabulary),
        codes(table.column("other_id"), vocabulary),
        table.column("step").to_numpy(),
        table.column("time").to_numpy(),
        {m.name: risk_scores(columns, m) for m in measures},
    )
    return series, vocabulary


def _rows_of_pair(series: PairSeries, key: int) -> np.ndarray:
    lo, hi = np.searchsorted(series.key, [key, key + 1])
    return np.arange(lo, hi)


def _event_traces(d: Dataset, run: RunInfo, measures: list[ReportMeasure], out: Collected):
    d.check_complete(run)
    events = d.read("events", run, _EVENT_COLUMNS)
    if events is None or events.num_rows == 0:
        return
    events = events.to_pandas().sort_values("event_index")
    # A fired event whose pair was never seen together once it started (its actor
    # left at once) has no conflict time, so no window to score: counted as skipped.
    unscored = (events.status != "fired") | events.conflict_time.isna()
    for kind in events.loc[unscored, "kind"]:
        out.skipped[kind] = out.skipped.get(kind, 0) + 1
    fired = events[~unscored]
    if fired.empty:
        return
    ids = pa.array(sorted(set(fired.actor) | set(fired.target)), pa.string())
    only = pc.field("ego_id").isin(ids) & pc.field("other_id").isin(ids)
    columns = ["step", "time", "ego_id", "other_id", *_measure_columns(measures)]
    pairs = d.read("pairs", run, columns, only)
    series, vocabulary = _series(pairs, measures)
    for ev in fired.itertuples():
        known = np.isin([ev.actor, ev.target], vocabulary).all()
        if known:
            a, b = np.searchsorted(vocabulary, [ev.actor, ev.target])
            rows = _rows_of_pair(series, int(pair_key(np.array([a]), np.array([b]))[0]))
        else:
            rows = np.empty(0, np.int64)
        near = series.time[rows]
        rows = rows[
            (near >= ev.start_time - TRACE_BEFORE_S) & (near <= ev.end_time + TRACE_AFTER_S)
        ]
        part = series.take(rows)
        out.traces.append(
            EventTrace(
                kind=ev.kind, scenario=run.scenario, run_id=run.run_id, event_id=ev.event_id,
                actor=ev.actor, target=ev.target, start_time=float(ev.start_time),
                conflict_time=float(ev.conflict_time), end_time=float(ev.end_time),
                min_ttc=float(ev.min_ttc) if ev.min_ttc is not None else math.nan,
                step_length_s=run.step_length_s, time=part.time, step=part.step, risk=part.risk,
            )
        )  # fmt: skip


def _conflicts(d: Dataset, run: RunInfo, runs: str) -> pd.DataFrame | None:
    table = d.read("encounters", run, _ENCOUNTER_COLUMNS, pc.field("min_ttc_2d") <= CONFLICT_TTC_S)
    if table is None or table.num_rows == 0:
        return None
    frame = table.to_pandas()
    if "conflict_type" not in frame:
        frame["conflict_type"] = None  # a dataset written before encounters had it
    frame["scenario"] = run.scenario
    frame["runs"] = runs
    return frame


def _heatmap(d: Dataset, run: RunInfo) -> Heatmap | None:
    """The field summed at pair midpoints on a grid (HEATMAP_CELLS along each side)."""
    agents = d.read("agents", run, ["step", "agent_id", "x", "y"])
    pairs = d.read("pairs", run, ["step", "ego_id", "other_id", "field"])
    if agents is None or agents.num_rows == 0 or pairs is None:
        return None
    vocabulary = words(agents.column("agent_id"), pairs.column("ego_id"), pairs.column("other_id"))
    steps = agents.column("step").to_numpy().astype(np.int64)
    span = int(steps.max()) + 1
    where = codes(agents.column("agent_id"), vocabulary) * span + steps
    order = np.argsort(where)
    where = where[order]
    x, y = agents.column("x").to_numpy()[order], agents.column("y").to_numpy()[order]
    pair_step = pairs.column("step").to_numpy().astype(np.int64)

    def position(column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = codes(pairs.column(column), vocabulary) * span + pair_step
        at = np.minimum(np.searchsorted(where, key), where.size - 1)
        return x[at], y[at], where[at] == key

    ex, ey, e_ok = position("ego_id")
    ox, oy, o_ok = position("other_id")
    ok = e_ok & o_ok

    def edges(v: np.ndarray) -> np.ndarray:
        cell = max(HEATMAP_MIN_CELL_M, float(np.ptp(v)) / HEATMAP_CELLS)
        return np.arange(v.min(), v.max() + cell, cell)

    x_edges, y_edges = edges(x), edges(y)
    field_sum, _, _ = np.histogram2d(
        ((ex + ox) / 2)[ok], ((ey + oy) / 2)[ok], bins=[x_edges, y_edges],
        weights=pairs.column("field").to_numpy().astype(np.float64)[ok],
    )  # fmt: skip
    presence, _, _ = np.histogram2d(x, y, bins=[x_edges, y_edges])
    return Heatmap(run.run_id, run.scenario, field_sum, presence, x_edges, y_edges)


def _control(d: Dataset, run: RunInfo, kinds: set[str], out: Collected) -> None:
    d.check_complete(run)
    columns = ["step", "time", "ego_id", "other_id", *_measure_columns(out.measures)]
    series, _ = _series(d.read("pairs", run, columns), out.measures)
    join = join_steps(run.step_length_s)
    by_name = {m.name: m for m in out.measures}
    for (name, threshold), n in list(out.fixed.items()):
        score = by_name[name].threshold_score(threshold)
        out.fixed[(name, threshold)] = n + count_episodes(series, name, score, join)
    for m in out.measures:
        out.histograms[m.name].add(series, m.name, join)
    for kind in sorted(kinds):
        if kind not in out.window_s:
            continue
        steps = max(1, round(out.window_s[kind] / run.step_length_s))
        per_measure = out.negatives.setdefault(kind, {m.name: [] for m in out.measures})
        for m in out.measures:
            per_measure[m.name].append(window_maxima(series, m.name, steps).astype(np.float32))
    out.control_hours += run.sim_time_s / 3600.0
    out.control_agent_hours += run.agent_steps * run.step_length_s / 3600.0


def collect(
    d: Dataset,
    measures: list[ReportMeasure],
    fixed_thresholds: list[tuple[str, float]],
    progress: Progress | None = None,
) -> Collected:
    """Both passes over ``d``: event traces, then the control runs' statistics.

    ``fixed_thresholds``: (measure, threshold in its unit) whose control episode
    counts are wanted exactly (the conventional thresholds that need no
    controls, and the reference)."""
    out = Collected(
        measures=measures,
        fixed={key: 0 for key in fixed_thresholds},
        histograms={m.name: EpisodeHistogram() for m in measures},
        event_runs=len(d.event_runs),
        control_runs=len(d.control_runs),
    )
    total = len(d.event_runs) + len(d.control_runs)
    done = 0
    conflicts = []
    for run in d.event_runs:
        _event_traces(d, run, measures, out)
        conflicts.append(_conflicts(d, run, "event"))
        done += 1
        if progress:
            progress(done, total, run.run_id)
    lengths: dict[str, list[float]] = {}
    for t in out.traces:
        lengths.setdefault(t.kind, []).append(t.window_s)
    out.window_s = {kind: float(np.median(v)) for kind, v in lengths.items()}
    kinds_of: dict[str, set[str]] = {}
    for run in d.event_runs:
        for control in d.controls_of[run.run_id]:
            kinds_of.setdefault(control, set()).update(run.event_kinds)
    for k, run in enumerate(d.control_runs):
        _control(d, run, kinds_of.get(run.run_id, set()), out)
        conflicts.append(_conflicts(d, run, "control"))
        if k == 0:
            out.heatmap = _heatmap(d, run)
        done += 1
        if progress:
            progress(done, total, run.run_id)
    for per_measure in out.negatives.values():
        for name, parts in per_measure.items():
            per_measure[name] = np.concatenate(parts) if parts else np.empty(0, np.float32)
    found = [c for c in conflicts if c is not None]
    out.conflicts = (
        pd.concat(found, ignore_index=True)
        if found
        else pd.DataFrame(columns=[*_ENCOUNTER_COLUMNS, "scenario", "runs"])
    )
    return out
