"""Running a campaign: plan what has not completed, run it on an engine, settle what the
workers could not record, and sum up."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Protocol

from bridge.campaign.lock import campaign_lock
from bridge.campaign.spec import (
    CONFLICT_TTC_S,
    Campaign,
    CampaignError,
)
from bridge.campaign.workers import EngineCallbacks, RunTask, run_local, run_ray
from bridge.sim.spec import DEFAULT_OUT


@dataclass
class CampaignResult:
    campaign: Campaign
    root: Path
    engine: str
    workers: int
    skipped: list[str]  # completed before, not redone
    ran: list[str]
    rows: dict[str, dict]  # run_id -> its runs.parquet row (every run of the campaign)
    wall_s: float
    events: dict[str, dict] = field(default_factory=dict)  # per event kind

    def status_of(self, run_id: str) -> str:
        row = self.rows.get(run_id)
        return row["status"] if row else "missing"

    @property
    def failed(self) -> list[str]:
        return [r.run_id for r in self.campaign.runs if self.status_of(r.run_id) != "completed"]

    @property
    def completed(self) -> list[str]:
        return [r.run_id for r in self.campaign.runs if self.status_of(r.run_id) == "completed"]

    def totals(self) -> dict[str, float]:
        done = [self.rows[r] for r in self.completed]

        def total(key: str) -> float:
            return sum((row.get(key) or 0) for row in done)

        return {
            "sim_time_s": total("sim_time_s"),
            "agent_steps": int(total("agent_steps")),
            "pairs_scored": int(total("pairs_scored")),
            "collisions": int(total("collisions")),
            "run_wall_s": total("wall_time_s"),
        }


def _row_status(root: Path) -> dict[str, dict]:
    from bridge.store.runs import readable_runs

    return {row["run_id"]: row for row in readable_runs(root).to_pylist()}


def _settle(root: Path, task: RunTask, result: dict) -> None:
    """Make the run's row tell what happened when the worker could not (died, failed early)."""
    from bridge.sim.run import first_record
    from bridge.store.runs import RunRecord, upsert_run

    if result["status"] == "completed":
        return
    spec = task.spec
    row = _row_status(root).get(spec.run_id)
    if row is not None and row["status"] == "completed":
        return  # its data is all there; the worker died after the last write
    if row is not None and row["status"] != "running" and not result.get("died"):
        return  # the run recorded its own end (failed with its error, or interrupted)
    now = datetime.now(UTC).isoformat(timespec="seconds")
    names = {f.name for f in fields(RunRecord)}
    if row is not None:
        record = RunRecord(**{k: v for k, v in row.items() if k in names and v is not None})
    else:
        record = first_record(spec, spec.run_id, spec.params, spec.events, status="failed")
        record.worker = result.get("worker") or ""
    if result.get("worker_pid") and (row is None or not row.get("worker")):
        record.worker = f"{os.uname().nodename}:{result['worker_pid']}"
    record.status = "interrupted" if result["status"] == "interrupted" else "failed"
    record.error = result.get("error") or "failed"
    if result.get("died") and row is not None and row["status"] == "failed" and row["error"]:
        # the run wrote its own end before its process exited (a SUMO error inside
        # a GIL-free step ends the process, bridge/sim/nogil_step.py): keep its words
        record.error = f"{row['error']}; {record.error}"
    record.finished_at = now
    if record.wall_time_s is None and result.get("wall_s") is not None:
        record.wall_time_s = result["wall_s"]
    upsert_run(root, record)


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def plan(campaign: Campaign, root: Path, force: bool = False) -> tuple[list, list]:
    """(runs to do, run ids skipped because they completed before)."""
    from bridge.store.runs import RunsFileError

    try:
        rows = _row_status(root) if (root / "runs.parquet").exists() else {}
    except RunsFileError as exc:  # nothing is run over a dataset we cannot read
        raise CampaignError(str(exc)) from None
    todo, skipped = [], []
    for run in campaign.runs:
        row = rows.get(run.run_id)
        if not force and row is not None and row["status"] == "completed":
            skipped.append(run.run_id)
        else:
            todo.append(run)
    return todo, skipped


class CampaignProgress(Protocol):
    """What :func:`run_campaign` reports as runs go (the command's progress bar)."""

    def started(self, task: RunTask, worker: int | None) -> None: ...

    def step(self, run_id: str, sim_time: float) -> None: ...

    def finished(self, task: RunTask, result: dict) -> None: ...

    def close(self) -> None: ...


#: called with the tasks about to run and the number of completed runs skipped
ProgressFactory = Callable[[Sequence[RunTask], int], CampaignProgress]


class _Silent:
    def started(self, task: RunTask, worker: int | None) -> None:
        pass

    def step(self, run_id: str, sim_time: float) -> None:
        pass

    def finished(self, task: RunTask, result: dict) -> None:
        pass

    def close(self) -> None:
        pass


def run_campaign(
    campaign: Campaign,
    root: str | Path | None = None,
    *,
    workers: int | None = None,
    engine: str = "local",
    address: str | None = None,
    force: bool = False,
    progress: ProgressFactory | None = None,
    on_plan: Callable[[list, list], None] | None = None,
    run_timeout: float | None = None,
) -> CampaignResult:
    """Run every run of ``campaign`` that has not completed into ``root``; never raises
    for a failed run (see :attr:`CampaignResult.failed`). ``progress(tasks, skipped)``
    makes the :class:`CampaignProgress` that hears about the runs as they go;
    ``on_plan(todo, skipped)`` hears the plan once the campaign holds its lock.
    ``run_timeout`` (else the file's ``run_timeout``) limits each run's wall seconds:
    a run still going then is stopped and recorded failed."""
    if engine not in ("local", "ray"):
        raise CampaignError(f"unknown engine {engine!r}; allowed: local, ray")
    root = Path(root or campaign.out or DEFAULT_OUT).resolve()
    started = time.perf_counter()
    with campaign_lock(root, campaign.name) as lock:
        todo, skipped = plan(campaign, root, force)
        if on_plan is not None:
            on_plan(todo, skipped)
        if engine == "local" or address is None:
            n_workers = workers or campaign.workers or default_workers()
        else:
            n_workers = workers or campaign.workers  # None: the cluster's CPUs
        if n_workers is not None:
            n_workers = max(1, min(n_workers, len(todo) or 1))
        env = tuple((k, os.environ[k]) for k in ("RISKNET_CACHE",) if k in os.environ)
        tasks = [RunTask(campaign.spec(run, root), campaign.zenoh, env) for run in todo]
        bar = progress(tasks, len(skipped)) if progress is not None else _Silent()
        try:

            def finished(task: RunTask, result: dict) -> None:
                _settle(root, task, result)
                bar.finished(task, result)

            callbacks = EngineCallbacks(bar.started, bar.step, finished)
            limit = run_timeout if run_timeout is not None else campaign.run_timeout
            if tasks:
                if engine == "local":
                    run_local(tasks, n_workers, callbacks, lock, limit)
                else:
                    run_ray(tasks, n_workers, address, callbacks, limit)
        finally:
            bar.close()
        rows = _row_status(root)
        ids = {r.run_id for r in campaign.runs}
        result = CampaignResult(
            campaign=campaign,
            root=root,
            engine=engine,
            workers=n_workers or 0,
            skipped=skipped,
            ran=[t.spec.run_id for t in tasks],
            rows={k: v for k, v in rows.items() if k in ids},
            wall_s=time.perf_counter() - started,
        )
        result.events = event_stats(root, campaign, result.rows)
        return result


def event_stats(root: Path, campaign: Campaign, rows: Mapping[str, dict]) -> dict[str, dict]:
    """Per event kind ("(none)" for runs without events), over the completed runs:
    runs, SUMO collisions in them, and from the events table: events fired,
    conflicts (fired with actor-target TTC < CONFLICT_TTC_S or contact) and
    actor-target collisions."""
    import pyarrow.parquet as pq

    stats: dict[str, dict] = {}

    def entry(kind: str) -> dict:
        return stats.setdefault(
            kind,
            {"runs": 0, "collisions": 0, "fired": 0, "conflicts": 0, "event_collisions": 0},
        )

    for run in campaign.runs:
        row = rows.get(run.run_id)
        if row is None or row["status"] != "completed":
            continue
        kinds = sorted({e.kind for e in run.events}) or ["(none)"]
        for kind in kinds:
            e = entry(kind)
            e["runs"] += 1
            e["collisions"] += int(row.get("collisions") or 0)
        folder = root / "events" / f"scenario={run.scenario}" / f"run={run.run_id}"
        for part in sorted(folder.glob("part-*.parquet")) if folder.is_dir() else []:
            table = pq.read_table(part, columns=["kind", "status", "min_ttc", "collision"])
            for ev in table.to_pylist():
                e = entry(ev["kind"])
                if ev["status"] != "fired":
                    continue
                e["fired"] += 1
                ttc = ev["min_ttc"]
                if ev["collision"] or (ttc is not None and ttc < CONFLICT_TTC_S):
                    e["conflicts"] += 1
                if ev["collision"]:
                    e["event_collisions"] += 1
    return dict(sorted(stats.items(), key=lambda kv: (kv[0] != "(none)", kv[0])))
