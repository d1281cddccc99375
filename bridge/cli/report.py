"""``risknet report``: the command, its progress bar and its summary (docs/evaluation.md)."""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

from bridge.cli.common import UserError, check_writable_dir, make_console


def _measure_list(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected measure names, e.g. field,ttc_2d,rss")
    return names


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", help="dataset root with event runs and their controls")
    p.add_argument(
        "--out", metavar="DIR", default=None, help="where report.md, report.json and "
        "figures/ go (default DATA/report)"
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print report.json on stdout")
    p.add_argument(
        "--measures",
        type=_measure_list,
        metavar="A,B,...",
        default=None,
        help="measures to rank (default field,drf,ttc,ttc_2d,thw,drac,rss; any registered "
        "column with a direction, see 'risknet measures'); ttc_2d, the reference, is "
        "always included",
    )
    p.add_argument(
        "--thresholds",
        metavar="FILE.toml",
        default=None,
        help="conventional thresholds to use instead, one 'MEASURE = VALUE' per line, "
        "in the measure's unit",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


class _Bar:
    """One bar over the runs read."""

    def __init__(self, console) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self.progress = Progress(
            TextColumn("[bold]report"), BarColumn(), MofNCompleteColumn(),
            TextColumn("runs read {task.description}"), console=console,
        )  # fmt: skip
        self.task = None

    def __call__(self, done: int, total: int, run_id: str) -> None:
        if self.task is None:
            self.progress.start()
            self.task = self.progress.add_task("", total=total)
        self.progress.update(self.task, completed=done, description=run_id)

    def close(self) -> None:
        if self.task is not None:
            self.progress.stop()


def _command_line(args: argparse.Namespace) -> str:
    parts = ["risknet", "report", args.data]
    if args.out:
        parts += ["--out", args.out]
    if args.measures:
        parts += ["--measures", ",".join(args.measures)]
    if args.thresholds:
        parts += ["--thresholds", args.thresholds]
    return " ".join(parts)


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def cmd_report(args: argparse.Namespace) -> int:
    from bridge.report import ReportError, build_report

    out = Path(args.out) if args.out else Path(args.data) / "report"
    if Path(args.data).is_dir():
        check_writable_dir(out)
    bar = None if args.no_progress or args.json else _Bar(make_console())
    started = time.perf_counter()
    try:
        result = build_report(
            args.data,
            out,
            measures=args.measures,
            thresholds_file=args.thresholds,
            progress=bar,
            command=_command_line(args),
        )
    except ReportError as exc:
        raise UserError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    wall_s = time.perf_counter() - started
    if args.json:
        print(json.dumps(result.data, indent=2))
        return 0
    print_summary(make_console(sys.stdout), result, wall_s, _peak_rss_mib())
    return 0


def _detected_lead(e: dict) -> str:
    lead = e["lead_time_s"]["median"]
    return f"{e['detected']}/{e['events']}" + ("" if lead is None else f", {lead:.1f} s")


def print_summary(console, result, wall_s: float, peak_mib: float) -> None:
    from rich.table import Table

    data = result.data
    table = Table(
        title="At an equal false-alarm rate (set b): detected / events, median lead time",
        title_justify="left",
    )
    per_kind = data["per_kind"]
    measures = list(data["overall"])
    table.add_column("event kind")
    for m in measures:
        table.add_column(m)
    for kind, per_measure in [*per_kind.items(), ("all", data["overall"])]:
        table.add_row(kind, *(_detected_lead(per_measure[m]) for m in measures))
    console.print(table)
    far = data["overall"]
    console.print(
        "false alarms per simulated hour at these thresholds: "
        + ", ".join(
            f"{m} {far[m]['false_alarms_per_h']:.1f}"
            for m in measures
            if far[m]["false_alarms_per_h"] is not None
        )
    )
    console.print(
        f"report: {data['runs']['event']} event runs, {data['runs']['control']} control runs "
        f"read in {wall_s:.1f} s, peak memory {peak_mib:.0f} MiB"
    )
    console.print(f"Written: {result.report_md}, {result.report_json}, {len(result.figures)} "
                  f"figures in {result.out_dir / 'figures'}")  # fmt: skip
