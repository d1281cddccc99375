"""``risknet bench``: the performance figures and the targets they are held to."""

from __future__ import annotations

import argparse
import json
import sys

from bridge.cli.common import (
    make_console,
)


# -- bench -------------------------------------------------------------------
def cmd_bench(args: argparse.Namespace) -> int:
    from bridge.benchmarks import runner as bench

    only = tuple(args.only or ())
    console = make_console()
    report = bench.run_bench(
        quick=args.quick,
        only=only,
        on_section=None if args.json else lambda name: console.print(f"bench: {name} ..."),
    )
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0 if not report["errors"] else 1
    from rich.table import Table

    out = make_console(sys.stdout)
    m = report["machine"]
    out.print(
        f"risknet bench ({'quick' if args.quick else 'full'}), {report['date']}, "
        f"{m['cpu']}, {m['cores']} cores, Python {m['python']}"
    )
    figures = Table(title="Figures", title_justify="left")
    figures.add_column("key")
    figures.add_column("value", justify="right")
    for key, value in bench.flatten_for_table(report):
        figures.add_row(key, value)
    out.print(figures)
    targets = Table(title="Targets", title_justify="left")
    for col in ("key", "measured", "target", ""):
        targets.add_column(col)
    for key, got, target, verdict in bench.target_rows(report):
        targets.add_row(key, f"{got:,.3f}" if isinstance(got, float) else str(got), target, verdict)
    out.print(targets)
    for name, error in report["errors"].items():
        if not name.endswith("_traceback"):
            out.print(f"[red]section {name} failed: {error}[/red]")
    return 0 if not report["errors"] else 1
