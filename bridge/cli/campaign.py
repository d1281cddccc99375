"""``risknet campaign``: the command, its progress bar and its summary."""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Mapping
from pathlib import Path

from bridge.cli.common import UserError, check_writable_dir, make_console, positive_int
from bridge.sim.spec import DEFAULT_OUT


class _Bar:
    """One progress bar for the whole campaign: simulated seconds of the runs to do,
    runs done / failed / running, ETA."""

    def __init__(self, console, name: str, tasks, skipped: int) -> None:
        self.total = sum(t.spec.duration for t in tasks)
        self.n = len(tasks)
        self.done = self.failed = 0
        self.sim: dict[str, float] = {}
        self.finished_sim = 0.0
        self.progress = None
        if not tasks:
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        self.progress = Progress(
            TextColumn("[bold]campaign {task.description}"),
            BarColumn(),
            TextColumn("{task.fields[done]}/{task.fields[n]} runs done"),
            TextColumn("{task.fields[failed]} failed"),
            TextColumn("{task.fields[running]} running"),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        )
        self.progress.start()
        self.task = self.progress.add_task(
            name, total=self.total or 1, done=0, failed=0, running=0, n=self.n
        )

    def _update(self) -> None:
        if self.progress is None:
            return
        self.progress.update(
            self.task,
            completed=self.finished_sim + sum(self.sim.values()),
            done=self.done,
            failed=self.failed,
            running=len(self.sim),
        )

    def started(self, task, worker) -> None:
        self.sim[task.spec.run_id] = 0.0
        self._update()

    def step(self, run_id: str, sim_time: float) -> None:
        if run_id in self.sim:
            self.sim[run_id] = sim_time
            self._update()

    def finished(self, task, result: dict) -> None:
        self.sim.pop(task.spec.run_id, None)
        self.finished_sim += task.spec.duration
        if result.get("status") == "completed":
            self.done += 1
        else:
            self.failed += 1
        self._update()

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


# -- the command --------------------------------------------------------------------------


def _progress_bar(name: str):
    def make(tasks, skipped: int) -> _Bar:
        return _Bar(make_console(), name, tasks, skipped)

    return make


def add_campaign_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE.toml", help="the campaign file (see README, Campaigns)")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="runs at once (default: the file's workers, else the CPU count; "
        "with --address: the cluster's CPUs)",
    )
    p.add_argument(
        "--engine",
        choices=("local", "ray"),
        default="local",
        help="local: a process pool on this machine (default); ray: Ray tasks "
        "(pip install 'risknet[ray]')",
    )
    p.add_argument(
        "--out", default=None, help=f"dataset root (default: the file's out, else {DEFAULT_OUT})"
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="RAY_ADDRESS",
        help="a Ray cluster to run on, e.g. auto or HOST:6379 (with --engine ray; "
        "default: a local Ray instance)",
    )
    p.add_argument(
        "--run-timeout",
        type=_run_timeout,
        default=None,
        metavar="SECONDS",
        help="wall seconds a run may take: one still going then is stopped and recorded "
        "failed, and the campaign goes on (default: the file's run_timeout, else no limit)",
    )
    p.add_argument("--force", action="store_true", help="redo every run, completed or not")
    p.add_argument("--dry-run", action="store_true", help="list the runs and what would run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=[],
        help="publish every run's live stream through the Zenoh router there (risknet "
        "router), replacing the file's zenoh setting; repeatable",
    )


def _run_timeout(text: str) -> float:
    from bridge.campaign.spec import run_timeout_seconds

    try:
        return run_timeout_seconds(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected wall seconds > 0, got {text!r}") from None


def escape(text: str) -> str:
    """``text`` printed as it is by rich (a name or an error may hold "[...]")."""
    from rich.markup import escape as rich_escape  # rich loads only when printing

    return rich_escape(text)


def _params_label(run, defaults: Mapping) -> str:
    changed = {k: v for k, v in run.params.items() if defaults.get(k) != v}
    return ", ".join(f"{k}={v}" for k, v in changed.items()) or "defaults"


def _duplicates_line(campaign) -> str:
    n = campaign.duplicates
    return (
        f"({n} matrix point{'s' if n > 1 else ''} gave the same run as another "
        f"(same scenario, parameters, events, seed and length) and {'are' if n > 1 else 'is'} "
        "run once)"
    )


def cmd_campaign(args: argparse.Namespace) -> int:
    import sumo_scenarios
    from bridge.campaign.runner import default_workers, run_campaign
    from bridge.campaign.spec import CampaignError, load_campaign
    from bridge.campaign.workers import check_ray_address, ray_available

    if args.address and args.engine != "ray":
        raise UserError("--address is for --engine ray")
    try:
        campaign = load_campaign(args.file)
    except CampaignError as exc:
        raise UserError(str(exc)) from None
    if args.connect:  # the workers publish through this router, whatever the file says
        campaign = _with_router(campaign, args.connect)
    root = Path(args.out or campaign.out or DEFAULT_OUT)
    out = make_console(sys.stdout)
    if args.dry_run:
        todo, skipped = _plan(campaign, root, args.force)
        todo_ids = {r.run_id for r in todo}
        from rich.table import Table

        title = f"campaign {escape(campaign.name)}: {len(campaign.runs)} runs"
        table = Table(title=title, title_justify="left")
        for col in ("run", "scenario", "params", "events", "seed", "sim s", "action"):
            table.add_column(col)
        for run in campaign.runs:
            defaults = sumo_scenarios.resolve_params(run.scenario, {})
            table.add_row(
                run.run_id,
                run.scenario,
                _params_label(run, defaults),
                run.events_label,
                str(run.seed),
                f"{run.duration:g}",
                "run" if run.run_id in todo_ids else "skip (completed)",
            )
        out.print(table)
        out.print(f"{len(todo)} to run, {len(skipped)} already completed in {escape(str(root))}")
        if campaign.duplicates:
            out.print(_duplicates_line(campaign))
        return 0
    check_writable_dir(root)
    if args.engine == "ray" and not ray_available():
        raise UserError("--engine ray needs Ray: pip install 'risknet[ray]' (or pip install ray)")
    if args.engine == "ray" and args.address:
        try:  # before the plan is printed and the output folder touched
            check_ray_address(args.address)
        except CampaignError as exc:
            raise UserError(str(exc)) from None
    _plan(campaign, root, args.force)  # an unreadable dataset: one line, before anything
    where = "local" if args.engine == "local" else f"Ray at {args.address or 'a local instance'}"
    workers = args.workers or campaign.workers
    if workers is None and not args.address:
        workers = default_workers()

    def announce(todo, skipped) -> None:
        """The plan, once the campaign holds its lock (a refused one prints none)."""
        if not todo:
            doing = "nothing to run"
        elif workers:
            n = min(workers, len(todo))
            doing = f"{len(todo)} to run on {n} worker{'s' if n > 1 else ''} ({where})"
        else:
            doing = f"{len(todo)} to run on the cluster's CPUs ({where})"
        out.print(
            f"campaign {escape(campaign.name)}: {len(campaign.runs)} runs, {len(skipped)} "
            f"already completed, {doing} -> {escape(str(root))}"
        )
        if campaign.duplicates:
            out.print(_duplicates_line(campaign))

    # SIGTERM ends the campaign as Ctrl-C does (bridge.sim.interrupts.terminate_as_interrupt): the
    # runs in flight are stopped and recorded as interrupted, not left to workers of no one
    try:
        result = run_campaign(
            campaign,
            root,
            workers=args.workers,
            engine=args.engine,
            address=args.address,
            force=args.force,
            progress=None if args.no_progress else _progress_bar(escape(campaign.name)),
            on_plan=announce,
            run_timeout=args.run_timeout,
        )
    except CampaignError as exc:
        raise UserError(str(exc)) from None
    print_summary(out, result)
    return 1 if result.failed else 0


def _plan(campaign, root: Path, force: bool):
    from bridge.campaign.runner import plan
    from bridge.campaign.spec import CampaignError

    if not root.is_dir():
        return campaign.runs, []
    try:
        return plan(campaign, root, force)
    except CampaignError as exc:
        raise UserError(str(exc)) from None


def _with_router(campaign, connect: list[str]):
    import dataclasses

    from bridge.live.bus import check_endpoints
    from bridge.live.options import LiveOptions, ZenohConfigError

    try:
        check_endpoints("--connect", connect)
    except ZenohConfigError as exc:
        raise UserError(str(exc)) from None
    return dataclasses.replace(campaign, zenoh=LiveOptions(enabled=True, connect=tuple(connect)))


def print_summary(console, result) -> None:
    from rich.table import Table

    from bridge.campaign.spec import CONFLICT_TTC_S

    c = result.campaign
    t = result.totals()
    failed = result.failed
    plural = "" if result.workers == 1 else "s"
    console.print(
        f"campaign {escape(c.name)}: {len(c.runs)} runs, {len(result.completed)} completed, "
        f"{len(failed)} failed or unfinished; this time ran {len(result.ran)}, skipped "
        f"{len(result.skipped)} already completed; {result.wall_s:.1f} s wall "
        f"({result.engine}, {result.workers or 'cluster'} worker{plural})"
    )
    console.print(
        f"completed runs: simulated {t['sim_time_s']:,.0f} s, agent-steps "
        f"{t['agent_steps']:,}, pairs scored {t['pairs_scored']:,}, SUMO collisions "
        f"{t['collisions']:,}"
    )
    if result.events:
        table = Table(title="Per event kind (completed runs)", title_justify="left")
        for col in (
            "event",
            "runs",
            "fired",
            f"conflicts (TTC<{CONFLICT_TTC_S:g}s or contact)",
            "actor-target collisions",
            "all collisions in runs",
        ):
            table.add_column(col)
        for kind, s in result.events.items():
            none = kind == "(none)"
            table.add_row(
                kind,
                str(s["runs"]),
                "-" if none else str(s["fired"]),
                "-" if none else str(s["conflicts"]),
                "-" if none else str(s["event_collisions"]),
                str(s["collisions"]),
            )
        console.print(table)
    if failed:
        console.print("Failed or unfinished runs (rerun the same command to redo them):")
        for run_id in failed:
            row = result.rows.get(run_id) or {}
            status, error = row.get("status", "missing"), row.get("error") or ""
            console.print(f"  {run_id}: {status}: {escape(error)}")
    root = result.root
    tables = "runs.parquet, agents/, pairs/, collisions/, events/"
    console.print(f"Data: {escape(str(root))}  ({tables})")
    console.print(f"Query it: {escape(runs_query_command(root, c.name))}", soft_wrap=True)


def _sql_text(value: str) -> str:
    return "'" + value.replace("'", "''") + "'"


def runs_query_command(root: Path, name: str) -> str:
    """A duckdb command line listing the campaign's runs, quoted for a POSIX shell
    whatever the name and the root hold (quotes, $, backslashes)."""
    sql = (
        "SELECT run_id, scenario, events, status, collisions FROM "
        f"read_parquet({_sql_text(f'{root}/runs.parquet')}) WHERE campaign = {_sql_text(name)}"
    )
    if "!" in sql:  # interactive bash expands ! even inside double quotes
        return f"duckdb -c {shlex.quote(sql)}"
    # inside double quotes the shell still reads \, ", $ and `
    quoted = "".join("\\" + ch if ch in '\\"$`' else ch for ch in sql)
    return f'duckdb -c "{quoted}"'
