"""The Zenoh options of the commands that run simulations or subscribe, and their checks."""

from __future__ import annotations

import argparse
import os

from bridge.cli.common import positive_seconds
from bridge.live.options import (
    DEFAULT_ALERTS,
    DEFAULT_BUDGET,
    DEFAULT_KEYEXPR,
    DEFAULT_PORT,
    PORT_ENV,
)

#: for benchmarks: a folder where each run's ZenohSink writes its stats() as RUN_ID.json
#: at close (the command-line counterpart of ``LiveOptions.stats_dir``)
STATS_ENV = "RISKNET_ZENOH_STATS"


def add_publish_options(p) -> None:
    """The Zenoh options of the commands that run simulations."""
    g = p.add_argument_group("live publishing over Zenoh (on by default)")
    g.add_argument("--no-zenoh", action="store_true", help="do not publish; write Parquet only")
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=[],
        help="join an existing Zenoh network (a router, or a risknet process "
        "started with --listen), e.g. tcp/10.0.0.5:7447; repeatable",
    )
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=[],
        help="let others connect on ENDPOINT, e.g. tcp/0.0.0.0:7448 (default: "
        f"tcp/127.0.0.1:{DEFAULT_PORT}, or a free loopback port if taken); repeatable",
    )
    g.add_argument(
        "--zenoh-config",
        metavar="FILE.json5",
        help="a Zenoh config file for everything else (TLS, access control, mode, scouting)",
    )
    g.add_argument(
        "--require-zenoh",
        action="store_true",
        help="exit with code 2 if the --connect network cannot be reached "
        "(default: one warning, the run goes on writing Parquet)",
    )
    g.add_argument(
        "--zenoh-budget",
        type=_budget,
        default=DEFAULT_BUDGET,
        metavar="FRACTION",
        help="share of the run's time the publisher may spend encoding and sending "
        f"tables (default {DEFAULT_BUDGET:g}); steps beyond it are not published, "
        "Parquet has them all; 1 = publish every step whatever it costs",
    )
    g.add_argument(
        "--alert",
        action="append",
        metavar="MEASURE>LEVEL[:CLEAR]",
        default=None,
        help="alert rule on a pair measure, e.g. 'field>20000:10000' or 'ttc<1.5:2.25' "
        f"(default: {', '.join(DEFAULT_ALERTS)}; 'none' for no alerts); repeatable",
    )


def _budget(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1], got {text!r}") from None
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1], got {text!r}")
    return value


def add_watch_options(p) -> None:
    """How a process that watches runs (``subscribe``, ``dashboard``) reaches them."""
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=None,
        help=f"endpoint of a run or router (default tcp/127.0.0.1:{DEFAULT_PORT}, "
        f"or ${PORT_ENV}); repeatable",
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=[],
        help="listen for runs started with --connect ENDPOINT; repeatable",
    )
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file")


def add_subscribe_arguments(p) -> None:
    p.add_argument(
        "keyexpr",
        nargs="?",
        default=DEFAULT_KEYEXPR,
        help="what to watch (default risknet/**; one run: risknet/RUN_ID/**; "
        "by prefix: 'risknet/highway-$*/**')",
    )
    add_watch_options(p)
    p.add_argument(
        "--json", action="store_true", help="one JSON line per message on stdout, for piping"
    )
    p.add_argument(
        "--top",
        type=int,
        default=None,
        metavar="N",
        help="riskiest pairs shown (view: default 10; --json: all rows unless given)",
    )
    p.add_argument(
        "--sort",
        default="field",
        metavar="MEASURE",
        help="rank pairs by this column (its direction comes from the run; default field)",
    )
    p.add_argument(
        "--columns",
        default=None,
        metavar="A,B,...",
        help="measure columns in the view (default: the sort column and other risk measures)",
    )
    p.add_argument(
        "--until-done",
        action="store_true",
        help="exit once every run seen has finished (its final status or its token is gone)",
    )
    p.add_argument(
        "--timeout",
        type=positive_seconds,
        default=None,
        metavar="S",
        help="exit after S seconds (exit code 1 if no run was reached by then)",
    )


def live_options_from_args(args):
    """Validate the Zenoh options (ZenohConfigError on bad input, before anything runs)."""
    from bridge.live.alerts import AlertRule
    from bridge.live.bus import check_endpoints
    from bridge.live.options import LiveOptions

    if args.no_zenoh:
        return LiveOptions(enabled=False)
    check_endpoints("--connect", args.connect)
    check_endpoints("--listen", args.listen)
    alerts = None
    if args.alert is not None:
        texts = [t for t in args.alert if t.strip().lower() != "none"]
        alerts = tuple(AlertRule.parse(t) for t in texts)
    return LiveOptions(
        enabled=True,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        config_file=args.zenoh_config,
        require=args.require_zenoh,
        alerts=alerts,
        budget=args.zenoh_budget,
        stats_dir=os.environ.get(STATS_ENV) or None,
    )


def open_live(args: argparse.Namespace):
    """Check the Zenoh options of a publishing command and open its session before
    anything is written: ``(bus, options)``, bus None with --no-zenoh; warnings of
    the session (e.g. an endpoint not reached yet) go to stderr as one line each."""
    import sys

    from bridge.cli.common import UserError
    from bridge.live.bus import open_bus
    from bridge.live.options import ZenohConfigError, ZenohUnavailable

    try:
        options = live_options_from_args(args)
        bus = open_bus(options)
    except (ZenohConfigError, ZenohUnavailable) as exc:
        raise UserError(str(exc)) from None
    for warning in bus.warnings if bus is not None else ():
        print(f"risknet: warning: {warning}", file=sys.stderr)
    return bus, options
