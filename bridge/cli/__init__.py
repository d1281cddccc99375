"""The ``risknet`` command: one module per command; the only place that parses
arguments or prints with rich.

Errors in user input print one line on stderr and exit with code 2, before
anything is written.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from bridge.benchmarks.runner import SECTIONS  # a tuple of names: light to import
from bridge.cli import campaign, predict, riskmap, run
from bridge.cli.common import EXIT_USAGE, Parser, UserError
from bridge.cli.live_args import add_subscribe_arguments
from bridge.sim.interrupts import terminate_as_interrupt


def _command(module: str, name: str):
    """The command ``name`` of ``bridge.cli.MODULE``, imported when it runs: building
    the parser stays light, so --help and most input errors answer at once."""

    def command(args: argparse.Namespace) -> int:
        import importlib

        return getattr(importlib.import_module(f"bridge.cli.{module}"), name)(args)

    return command


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="risknet", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    p = sub.add_parser("scenarios", help="list scenario families and their parameters")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_command("info", "cmd_scenarios"))

    p = sub.add_parser("bench", help="performance figures, as ratios measured in one run")
    p.add_argument("--quick", action="store_true", help="short version, a few minutes")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument(
        "--only",
        action="append",
        choices=SECTIONS,
        help="run only this section (repeatable)",
    )
    p.set_defaults(func=_command("bench", "cmd_bench"))

    p = sub.add_parser("measures", help="list the risk measures and the engine parameters")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_command("info", "cmd_measures"))

    p = sub.add_parser("run", help="one headless simulation, scored every step, into Parquet")
    p.add_argument("scenario", help="scenario family: highway, intersection, roundabout or city")
    run.add_run_options(p, duration=60.0)
    p.add_argument("--run-id", help="run id (default: scenario, seed, time stamp)")
    p.add_argument(
        "--event",
        action="append",
        metavar="KIND[:P=V,...]",
        help="inject a long-tail event, e.g. cut_in:gap=4 (see 'risknet scenarios'); repeatable",
    )
    from bridge.cli.control_args import add_control_options

    add_control_options(p)
    p.set_defaults(func=_command("run", "cmd_run"))

    p = sub.add_parser("demo", help="a short run of every scenario family into one dataset")
    run.add_run_options(p, duration=120.0, params=False)
    p.add_argument(
        "--no-forecast", dest="forecast", action="store_false", help="no risk forecasting"
    )
    # the demo forecasts (constant velocity: quick; --forecast-model learned for the
    # predictor) unless told not to
    p.set_defaults(
        func=_command("run", "cmd_demo"), out="risknet-demo", forecast=True, forecast_model="cv"
    )

    p = sub.add_parser("subscribe", help="live view of the runs publishing over Zenoh")
    add_subscribe_arguments(p)
    p.set_defaults(func=_command("subscribe", "cmd_subscribe"))

    p = sub.add_parser("campaign", help="many headless runs from a TOML matrix, resumable")
    campaign.add_campaign_arguments(p)
    p.set_defaults(func=_command("campaign", "cmd_campaign"))

    from bridge.cli import report  # argument definitions only: light to import

    p = sub.add_parser("report", help="which measure warns first, with how many false alarms")
    report.add_report_arguments(p)
    p.set_defaults(func=_command("report", "cmd_report"))

    predict.add_train_arguments(sub.add_parser("train", help="train the trajectory predictor"))
    predict.add_evaluate_arguments(
        sub.add_parser("evaluate", help="evaluate a predictor checkpoint")
    )

    p = sub.add_parser("riskmap", help="the forecast risk map of one ego at one moment of a run")
    riskmap.add_riskmap_arguments(p)
    p.set_defaults(func=_command("riskmap", "cmd_riskmap"))

    from bridge.cli import replay  # argument definitions only: light to import

    p = sub.add_parser("replay", help="score a highD/inD/rounD/exiD recording into a dataset")
    replay.add_replay_arguments(p)
    p.set_defaults(func=_command("replay", "cmd_replay"))
    p = sub.add_parser("export", help="a stored run as a highD/inD/rounD recording or SSAM .trj")
    replay.add_export_arguments(p)
    p.set_defaults(func=_command("replay", "cmd_export"))

    from bridge.cli import dashboard  # argument definitions only: light to import

    p = sub.add_parser("dashboard", help="the live risk map in a browser, or a stored run")
    dashboard.add_dashboard_arguments(p)
    p.set_defaults(func=_command("dashboard", "cmd_dashboard"))

    from bridge.cli import serve  # argument definitions only: light to import

    p = sub.add_parser("serve", help="the scoring service: frames in, pairs out, over Zenoh")
    serve.add_serve_arguments(p)
    p.set_defaults(func=_command("serve", "cmd_serve"))

    p = sub.add_parser("router", help="a Zenoh router where runs and subscribers meet")
    serve.add_router_arguments(p)
    p.set_defaults(func=_command("serve", "cmd_router"))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from bridge.sim.allocator import retain_freed_heap

    retain_freed_heap()  # large scenes: no page faults on every step's columns
    parser = build_parser()
    with terminate_as_interrupt():
        return _main(parser, argv)


def _main(parser, argv) -> int:
    try:
        args = parser.parse_args(argv)
        if getattr(args, "out", None) == "":  # Path("") is the current folder
            raise UserError("--out: an empty path (an unset variable?); name a folder or file")
        return args.func(args)
    except UserError as exc:
        print(f"risknet: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("risknet: interrupted", file=sys.stderr)
        return 130
