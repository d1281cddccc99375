"""Names, defaults and command-line options of live publishing (light: no pyarrow, no zenoh).

``bridge.cli`` builds its parser from here so that ``risknet --help`` and
input errors stay fast; the machinery is in ``bridge.live`` and
``bridge.subscribe``.
"""

from __future__ import annotations

import argparse
import os

KEY_PREFIX = "risknet"
ARROW_STREAM = "application/vnd.apache.arrow.stream"
JSON = "application/json"
DEFAULT_KEYEXPR = "risknet/**"
DEFAULT_PORT = 7448  # zenohd routers use 7447; risknet's embedded peer stays beside it
PORT_ENV = "RISKNET_ZENOH_PORT"
STATS_ENV = "RISKNET_ZENOH_STATS"  # a folder: each ZenohSink writes its stats() there at close
# The publisher thread's CPU (encoding and putting tables) may use this share
# of the run's wall time; steps beyond it are not published (Parquet has them).
# It shares the GIL with the stepping thread, so this bounds what live
# publishing costs the simulation, whatever the subscribers do. The bucket sees
# only the publisher thread; Zenoh's own transmit threads cost several times
# more. Measured (highway, 2 cores, slow subscriber vs none, alternating):
# 0.025 cost the run 12-15 %, 0.005 cost it 1.5 %, hence 0.005.
DEFAULT_BUDGET = 0.005

# Default alert levels, used for the columns that are registered. The field:
# about 1.5x the 99.9th percentile of the demo's pairs; TTC < 1.5 s is the
# conflict label used in the literature (REFERENCES.md).
DEFAULT_ALERTS = ("field>20000:10000", "ttc<1.5:2.25")


def default_port() -> int:
    value = os.environ.get(PORT_ENV, "")
    try:
        port = int(value) if value else DEFAULT_PORT
    except ValueError:
        raise ZenohConfigError(f"{PORT_ENV}={value!r} is not a port number") from None
    if not 0 < port < 65536:
        raise ZenohConfigError(f"{PORT_ENV}={value!r} is not a port number")
    return port


def default_endpoint() -> str:
    """The loopback endpoint a run listens on and a subscriber connects to by default."""
    return f"tcp/127.0.0.1:{default_port()}"


def key(run_id: str, topic: str) -> str:
    return f"{KEY_PREFIX}/{run_id}/{topic}"


class ZenohConfigError(ValueError):
    """A bad endpoint, config file or alert rule (user input: exit code 2)."""


class ZenohUnavailable(RuntimeError):
    """Zenoh could not join the requested network (fatal only with --require-zenoh)."""


# -- command-line options (``risknet run`` / ``risknet demo``) ----------------------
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


def add_subscribe_arguments(p) -> None:
    p.add_argument(
        "keyexpr",
        nargs="?",
        default=DEFAULT_KEYEXPR,
        help="what to watch (default risknet/**; one run: risknet/RUN_ID/**; "
        "by prefix: 'risknet/highway-$*/**')",
    )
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
        type=float,
        default=None,
        metavar="S",
        help="exit after S seconds (exit code 1 if no run was reached by then)",
    )
