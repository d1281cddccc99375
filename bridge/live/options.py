"""Names, defaults and command-line options of live publishing (light: no pyarrow, no zenoh).

Kept free of pyarrow and zenoh so that ``risknet --help`` and input errors stay
fast; the machinery is in the other modules of ``bridge.live``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bridge.live.alerts import AlertRule

KEY_PREFIX = "risknet"
ARROW_STREAM = "application/vnd.apache.arrow.stream"
JSON = "application/json"
DEFAULT_KEYEXPR = "risknet/**"
DEFAULT_PORT = 7448  # zenohd routers use 7447; risknet's embedded peer stays beside it
PORT_ENV = "RISKNET_ZENOH_PORT"
# The publisher thread's CPU (encoding and putting tables) may use this share
# of the run's wall time; steps beyond it are not published (Parquet has them).
# It shares the GIL with the stepping thread, so this bounds what live
# publishing costs the simulation, whatever the subscribers do. The bucket sees
# only the publisher thread; Zenoh's own transmit threads cost several times
# more. Measured (highway, 2 cores, slow subscriber vs none, alternating):
# 0.025 cost the run 12-15 %, 0.005 cost it 1.5 %, hence 0.005 (docs/performance.md).
DEFAULT_BUDGET = 0.005

# Default alert levels, used for the columns that are registered. The field:
# about 1.5x the 99.9th percentile of the demo's pairs; TTC < 1.5 s is the
# conflict label used in the literature (docs/references.md).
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


# published as Arrow IPC: pairs and agents every step, forecast on forecast steps
TABLE_TOPICS = ("pairs", "agents", "forecast")
STATE_TABLES = ("pairs", "agents")  # what the state queryable answers with


def key(run_id: str, topic: str) -> str:
    return f"{KEY_PREFIX}/{run_id}/{topic}"


class ZenohConfigError(ValueError):
    """A bad endpoint, config file or alert rule (user input: exit code 2)."""


class ZenohUnavailable(RuntimeError):
    """Zenoh could not join the requested network (fatal only with --require-zenoh)."""


@dataclass
class LiveOptions:
    """How a run publishes: endpoints (see :meth:`LiveBus.open`), alerts and hand-off size."""

    enabled: bool = True
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    require: bool = False
    alerts: tuple[AlertRule, ...] | None = None  # None: default_alert_rules()
    queue_steps: int = 8  # steps waiting for the publisher thread; the oldest is dropped
    status_period_s: float = 1.0  # simulated seconds between status messages
    budget: float | None = DEFAULT_BUDGET  # publisher CPU / run wall time; None: no limit
    stats_dir: str | None = None  # each sink writes its stats() there as RUN_ID.json at close
