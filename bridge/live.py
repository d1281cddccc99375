"""Live risk over Zenoh: the session a run publishes on, alerts, and the ZenohSink.

Key layout (``R`` is the run id, printed at start and stored in ``runs.parquet``)::

    risknet/R/pairs    one message per step: Arrow IPC stream of the step's pairs
    risknet/R/agents   one message per step: Arrow IPC stream of the step's agents
    risknet/R/alerts   JSON: a pair's measure crossed its alert level (raised / cleared)
    risknet/R/status   JSON, once per simulated second and once at the end (final)
    risknet/R/state    queryable: the latest step's pairs (``state/agents``, ``?table=``)
    risknet/R/alive    liveliness token, declared for the life of the run

Tables carry the same columns as the Parquet dataset (``bridge.tables``),
with encoding ``application/vnd.apache.arrow.stream``; their schema metadata
holds the run id, table, step, time and each column's unit and direction,
and every sample has a small JSON attachment ``{"step", "time", "t_step",
"t_pub"}`` (wall-clock seconds when the step was handed over and when it was
put) so a subscriber can measure latency.

The stepping thread never waits on the network: :meth:`ZenohSink.write`
checks the alert levels (vectorised), keeps a reference to the step and
appends it to a bounded hand-off queue (the oldest step is dropped when it is
full). A publisher thread encodes and puts, with congestion control DROP, and
only encodes a table while some subscriber matches it. Parquet stays the
durable record; the live topics may lose messages.
"""

from __future__ import annotations

import collections
import contextlib
import ipaddress
import json
import math
import os
import re
import socket
import threading
import time as wallclock
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from bridge.live_options import (  # noqa: F401  (re-exported)
    ARROW_STREAM,
    DEFAULT_ALERTS,
    DEFAULT_BUDGET,
    DEFAULT_PORT,
    JSON,
    KEY_PREFIX,
    PORT_ENV,
    STATS_ENV,
    ZenohConfigError,
    ZenohUnavailable,
    add_publish_options,
    default_endpoint,
    default_port,
    key,
)
from bridge.tables import (
    AGENTS_SCHEMA,
    Vocabulary,
    agents_columns,
    build_table,
    pairs_columns,
    pairs_schema,
)
from risknet.frame import KIND_LABELS, PairScores

if TYPE_CHECKING:
    import zenoh

    from bridge.run import RunContext
    from bridge.stepper import StepState

TABLE_TOPICS = ("pairs", "agents")
STATE_TABLES = ("pairs", "agents")
BUDGET_BURST_S = 0.05


# -- session -------------------------------------------------------------------
def zenoh_config(
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    mode: str = "peer",
) -> zenoh.Config:
    """A Zenoh config: ``config_file`` (JSON5) if given, else a loopback peer.

    Without a file: peer mode, multicast scouting off, listening only on the
    ``listen`` endpoints and connecting to ``connect``. With a file the file
    decides everything (mode, scouting, TLS, access control) except the
    endpoints named here, which replace the file's.
    """
    import zenoh

    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ZenohConfigError(f"--zenoh-config {path}: no such file")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error types
            raise ZenohConfigError(f"--zenoh-config {path}: {_one_line(exc)}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        return cfg
    try:
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except Exception as exc:
        raise ZenohConfigError(f"zenoh endpoints: {_one_line(exc)}") from None
    return cfg


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    # zenoh appends Rust source locations ("at /root/.cargo/...rs:61."): noise for users.
    text = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", text)
    return text[:300]


_ENDPOINT = re.compile(r"^(?P<protocol>[a-z0-9+-]+)/(?P<address>[^#?]+)(?P<rest>[#?].*)?$")
# Protocols whose address is HOST:PORT (Zenoh's endpoint syntax: PROTOCOL/ADDRESS,
# optionally followed by ?config and #metadata); others (unixsock-stream, serial,
# vsock) are passed to Zenoh as they are.
_HOST_PORT_PROTOCOLS = {"tcp", "udp", "tls", "quic", "ws"}
_HOSTNAME = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*\.?$")


def _endpoint_problem(endpoint: str) -> str | None:
    """Why ``endpoint`` cannot be a valid Zenoh endpoint, or None."""
    match = _ENDPOINT.match(endpoint)
    if match is None:
        return "not PROTOCOL/ADDRESS"
    if match["protocol"] not in _HOST_PORT_PROTOCOLS:
        return None
    host, sep, port = match["address"].rpartition(":")
    if not sep or not host:
        return "no HOST:PORT"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        return f"bad port {port!r} (0-65535)"
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"bad IPv6 address {host!r}"
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return f"bad IPv4 address {host!r}"
    elif not _HOSTNAME.match(host):
        return f"bad host name {host!r}"
    return None


def check_endpoints(option: str, endpoints: Iterable[str]) -> None:
    for endpoint in endpoints:
        problem = _endpoint_problem(endpoint)
        if problem is not None:
            raise ZenohConfigError(
                f"{option} {endpoint!r}: {problem}; expected a Zenoh endpoint "
                "such as tcp/127.0.0.1:7448"
            )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _connected(session: zenoh.Session) -> bool:
    info = session.info
    return bool(list(info.routers_zid()) or list(info.peers_zid()))


@dataclass
class LiveBus:
    """An open Zenoh session for publishing, with what was asked and what happened."""

    session: zenoh.Session
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None
    notes: list[str] = field(default_factory=list)  # information lines (fallback port)
    warnings: list[str] = field(default_factory=list)  # e.g. unreachable --connect
    _closed: bool = False

    @classmethod
    def open(
        cls,
        *,
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
        config_file: str | Path | None = None,
        require: bool = False,
        connect_wait_s: float = 1.0,
    ) -> LiveBus:
        """Open the run's session.

        Default (no endpoints, no file): listen on :func:`default_endpoint`,
        or on a free loopback port if that one is taken (noted). An explicit
        ``listen`` endpoint that cannot be bound is an error. An unreachable
        ``connect`` endpoint is a warning (Zenoh keeps retrying in the
        background) or, with ``require``, :class:`ZenohUnavailable`.
        """
        import zenoh

        check_endpoints("--connect", connect)
        check_endpoints("--listen", listen)
        connect, listen = list(connect), list(listen)
        notes: list[str] = []
        default_listen = not listen and not connect and config_file is None
        if default_listen:
            listen = [default_endpoint()]
        try:
            session = zenoh.open(
                zenoh_config(connect=connect, listen=listen, config_file=config_file)
            )
        except ZenohConfigError:
            raise
        except Exception as exc:
            if not default_listen:
                message = f"zenoh: cannot open a session ({_one_line(exc)})"
                if listen:
                    raise ZenohConfigError(message) from None
                raise ZenohUnavailable(message) from None
            busy = listen[0]
            listen = [f"tcp/127.0.0.1:{_free_port()}"]
            try:
                session = zenoh.open(zenoh_config(listen=listen))
            except Exception as exc2:
                raise ZenohUnavailable(
                    f"zenoh: cannot open a session ({_one_line(exc2)})"
                ) from None
            notes.append(f"zenoh: {busy} is taken, listening on {listen[0]} instead")
        bus = cls(
            session=session,
            listen=listen,
            connect=connect,
            config_file=None if config_file is None else str(config_file),
            notes=notes,
        )
        if connect:
            deadline = wallclock.monotonic() + connect_wait_s
            while not _connected(session) and wallclock.monotonic() < deadline:
                wallclock.sleep(0.02)
            if not _connected(session):
                message = f"zenoh: cannot reach {', '.join(connect)}"
                if require:
                    bus.close()
                    raise ZenohUnavailable(f"{message} (--require-zenoh)")
                bus.warnings.append(
                    f"{message}; the run goes on and writes Parquet, Zenoh keeps retrying"
                )
        return bus

    def subscribe_hint(self) -> str:
        """The command that watches this bus from another terminal."""
        if self.listen:
            endpoint = self.listen[0]
            if endpoint == default_endpoint():
                return "risknet subscribe"
            return f"risknet subscribe --connect {endpoint}"
        if self.connect:
            return f"risknet subscribe --connect {self.connect[0]}"
        return "risknet subscribe --zenoh-config " + str(self.config_file)

    def where(self) -> str:
        parts = []
        if self.listen:
            parts.append("listening on " + ", ".join(self.listen))
        if self.connect:
            parts.append("connected to " + ", ".join(self.connect))
        if self.config_file:
            parts.append(f"config {self.config_file}")
        return "; ".join(parts) or "no endpoints"

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self.session.close()

    def __enter__(self) -> LiveBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- alerts --------------------------------------------------------------------
_RULE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(>=|<=|>|<)\s*([^:\s]+)\s*(?::\s*(\S+))?\s*$")


@dataclass(frozen=True)
class AlertRule:
    """Raise when ``column`` crosses ``threshold``; clear when it is back past ``clear``.

    ``higher_is_riskier``: raise at ``value >= threshold`` and clear at
    ``value < clear`` (clear <= threshold), else raise at ``value <=
    threshold`` and clear at ``value > clear`` (clear >= threshold).
    """

    column: str
    threshold: float
    clear: float
    higher_is_riskier: bool

    @classmethod
    def parse(cls, text: str, columns: Iterable[str] | None = None) -> AlertRule:
        """``MEASURE>LEVEL[:CLEAR]`` or ``MEASURE<LEVEL[:CLEAR]``, e.g. ``field>20000:10000``.

        Without ``CLEAR`` the alert clears at half the level (``>``) or at
        1.5 times it (``<``).
        """
        from risknet.measures import COLUMNS

        match = _RULE.match(text)
        if not match:
            raise ZenohConfigError(
                f"--alert {text!r}: expected MEASURE>LEVEL[:CLEAR] or MEASURE<LEVEL[:CLEAR]"
            )
        name, op, level, clear = match.groups()
        known = list(COLUMNS if columns is None else columns)
        if name not in known:
            raise ZenohConfigError(f"--alert {text!r}: unknown measure {name!r}; known: {known}")
        try:
            threshold = float(level)
            clear_value = float(clear) if clear is not None else None
        except ValueError:
            raise ZenohConfigError(f"--alert {text!r}: levels must be numbers") from None
        higher = op.startswith(">")
        if clear_value is None:
            clear_value = threshold * 0.5 if higher else threshold * 1.5
        if not (math.isfinite(threshold) and math.isfinite(clear_value)):
            raise ZenohConfigError(f"--alert {text!r}: levels must be finite")
        if (higher and clear_value > threshold) or (not higher and clear_value < threshold):
            raise ZenohConfigError(
                f"--alert {text!r}: the clear level must be on the safe side of the alert level"
            )
        return cls(name, threshold, clear_value, higher)

    def describe(self) -> str:
        op = ">" if self.higher_is_riskier else "<"
        return f"{self.column}{op}{self.threshold:g}:{self.clear:g}"


def default_alert_rules(columns: Iterable[str] | None = None) -> list[AlertRule]:
    from risknet.measures import COLUMNS

    known = set(COLUMNS if columns is None else columns)
    return [
        AlertRule.parse(text, columns=known)
        for text in DEFAULT_ALERTS
        if _RULE.match(text).group(1) in known
    ]


@dataclass
class _Active:
    alert_id: int
    since_step: int
    since_time: float
    peak: float
    value: float
    ego_id: str
    other_id: str


def _member(values: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """``np.isin`` for the short key arrays of one step: a set lookup per value, about
    10x cheaper here than isin's sort-based general case (measured 108 us a call)."""
    members = set(pool.tolist())
    return np.fromiter((v in members for v in values.tolist()), dtype=bool, count=values.size)


class AlertTracker:
    """Hysteresis per unordered pair and rule: one conflict is one ``raised`` and one ``cleared``.

    Per step the work is vectorised over the pairs (one comparison per rule,
    then set operations on integer pair keys); Python touches only the alerts
    that change (raised or cleared) and the ones active. A rule keeps at most
    ``max_active`` alerts open; further crossings are counted as suppressed.
    """

    def __init__(self, rules: Sequence[AlertRule], run_id: str, max_active: int = 1000) -> None:
        self.rules = list(rules)
        self.run_id = run_id
        self.max_active = max_active
        self.active: dict[str, dict[int, _Active]] = {r.column: {} for r in self.rules}
        self._ids = Vocabulary()  # stable codes of the agent ids (pair keys are built from them)
        self._next_id = 1
        self.raised = 0
        self.cleared = 0
        self.suppressed = 0

    @property
    def open_alerts(self) -> int:
        return sum(len(a) for a in self.active.values())

    def update(self, scores: PairScores) -> list[dict]:
        frame, pairs = scores.frame, scores.pairs
        messages: list[dict] = []
        present: set | None = None
        for rule in self.rules:
            values = scores.measures.get(rule.column)
            active = self.active[rule.column]
            if values is None:
                continue
            higher = rule.higher_is_riskier
            hot = values >= rule.clear if higher else values <= rule.clear
            rows = np.flatnonzero(hot)
            if rows.size == 0 and not active:
                continue
            ci = self._ids.codes(frame.agent_id[pairs.i[rows]]).astype(np.int64)
            cj = self._ids.codes(frame.agent_id[pairs.j[rows]]).astype(np.int64)
            keys = (np.minimum(ci, cj) << 32) | np.maximum(ci, cj)
            hot_values = values[rows]
            # One row per unordered pair: the riskier of its two orders.
            order = np.lexsort((-hot_values if higher else hot_values, keys))
            sorted_keys = keys[order]
            first = np.ones(sorted_keys.size, dtype=bool)
            first[1:] = sorted_keys[1:] != sorted_keys[:-1]
            pick = order[first]
            keys, rows, hot_values = keys[pick], rows[pick], hot_values[pick]
            if active:
                open_keys = np.fromiter(active, dtype=np.int64, count=len(active))
                still = _member(open_keys, keys)
                for k in open_keys[~still].tolist():
                    if present is None:
                        present = set(frame.agent_id.tolist())
                    messages.append(self._cleared(rule, active.pop(k), frame, present, k))
                is_open = _member(keys, open_keys[still])
                for k, value in zip(
                    keys[is_open].tolist(), hot_values[is_open].tolist(), strict=True
                ):
                    state = active[k]
                    state.value = value
                    if (value > state.peak) if higher else (value < state.peak):
                        state.peak = value
                new = ~is_open
            else:
                new = np.ones(keys.size, dtype=bool)
            past = hot_values >= rule.threshold if higher else hot_values <= rule.threshold
            new &= past
            candidates = np.flatnonzero(new)
            room = self.max_active - len(active)
            if candidates.size > room:
                self.suppressed += candidates.size - max(room, 0)
                candidates = candidates[
                    np.argsort(-hot_values[candidates] if higher else hot_values[candidates])
                ][: max(room, 0)]
            for idx in candidates.tolist():
                row, value = int(rows[idx]), float(hot_values[idx])
                i, j = int(pairs.i[row]), int(pairs.j[row])
                state = _Active(
                    self._next_id,
                    frame.step,
                    frame.time,
                    value,
                    value,
                    str(frame.agent_id[i]),
                    str(frame.agent_id[j]),
                )
                self._next_id += 1
                active[int(keys[idx])] = state
                self.raised += 1
                messages.append(self._raised(rule, state, frame, scores, row))
        return messages

    def _base(self, event: str, rule: AlertRule, state: _Active, frame) -> dict:
        return {
            "run_id": self.run_id,
            "event": event,
            "alert_id": state.alert_id,
            "measure": rule.column,
            "rule": rule.describe(),
            "threshold": rule.threshold,
            "clear_at": rule.clear,
            "step": frame.step,
            "time": round(frame.time, 6),
            "ego_id": state.ego_id,
            "other_id": state.other_id,
        }

    def _raised(self, rule, state, frame, scores, row) -> dict:
        pairs = scores.pairs
        i, j = int(pairs.i[row]), int(pairs.j[row])
        message = self._base("raised", rule, state, frame)
        message["value"] = _finite(state.value)
        message["ego_kind"] = KIND_LABELS[int(frame.kind[i])]
        message["other_kind"] = KIND_LABELS[int(frame.kind[j])]
        for name in ("distance",):
            if name in scores.measures:
                message[name] = _finite(float(scores.measures[name][row]))
        return message

    def _cleared(self, rule, state, frame, present, pair_key, reason: str | None = None) -> dict:
        self.cleared += 1
        if reason is None:
            lo, hi = self._ids.word(pair_key >> 32), self._ids.word(pair_key & 0xFFFFFFFF)
            reason = "below" if lo in present and hi in present else "gone"
        message = self._base("cleared", rule, state, frame)
        message.update(
            reason=reason,
            peak=_finite(state.peak),
            last_value=_finite(state.value),
            since_step=state.since_step,
            since_time=round(state.since_time, 6),
            duration_s=round(frame.time - state.since_time, 6),
        )
        return message

    def finish(self, frame) -> list[dict]:
        """Clear every alert still open when the run ends."""
        out = []
        for rule in self.rules:
            active = self.active[rule.column]
            for k, state in list(active.items()):
                out.append(self._cleared(rule, state, frame, None, k, "run ended"))
            active.clear()
        return out


def _finite(value: float) -> float | None:
    """JSON has no NaN or infinity: they become null."""
    return value if math.isfinite(value) else None


# -- Arrow encoding ------------------------------------------------------------
_KIND_DICTIONARY = pa.array(list(KIND_LABELS), type=pa.string())
_FAST_PAIR_COLUMNS = {"step", "time", "ego_id", "other_id", "ego_kind", "other_kind"}


def column_metadata(names: Iterable[str]) -> dict[str, dict]:
    """Unit and direction of each registered measure column, for the schema metadata."""
    from risknet.measures import COLUMNS

    return {
        name: {
            "unit": COLUMNS[name].unit,
            "higher_is_riskier": COLUMNS[name].higher_is_riskier,
            "description": COLUMNS[name].description,
        }
        for name in names
        if name in COLUMNS
    }


def pairs_arrow(scores: PairScores, schema: pa.Schema) -> pa.Table:
    """The step's pairs as an Arrow table of ``schema`` (the Parquet schema).

    Equal to ``build_table([pairs_columns(scores)], schema)`` but ~20x faster
    for large steps: ids and kinds are dictionary arrays built from the
    Frame's N ids and the pair indices, not from P Python strings. Columns it
    does not know take the general path.
    """
    if any(f.name not in _FAST_PAIR_COLUMNS and f.name not in scores.measures for f in schema):
        return build_table([pairs_columns(scores)], schema)
    frame, pairs = scores.frame, scores.pairs
    p = pairs.size
    ids = pa.array(frame.agent_id, type=pa.string())
    kinds = frame.kind.astype(np.int32)
    index = {
        "ego": pairs.i.astype(np.int32, copy=False),
        "other": pairs.j.astype(np.int32, copy=False),
    }
    arrays = []
    for f in schema:
        name = f.name
        if name == "step":
            array = pa.array(np.full(p, frame.step, dtype=np.int32), type=f.type)
        elif name == "time":
            array = pa.array(np.full(p, frame.time, dtype=np.float64), type=f.type)
        elif name in ("ego_id", "other_id"):
            array = pa.DictionaryArray.from_arrays(pa.array(index[name[:-3]]), ids)
        elif name in ("ego_kind", "other_kind"):
            array = pa.DictionaryArray.from_arrays(
                pa.array(kinds[index[name[:-5]]]), _KIND_DICTIONARY
            )
        else:
            array = pa.array(scores.measures[name].astype(np.float32, copy=False), type=f.type)
        if array.type != f.type:
            array = array.cast(f.type)
        arrays.append(array)
    return pa.Table.from_arrays(arrays, schema=schema)


def agents_arrow(scores: PairScores, schema: pa.Schema = AGENTS_SCHEMA) -> pa.Table:
    """The step's agents as an Arrow table of ``schema`` (the Parquet schema).

    Equal to ``build_table([agents_columns(scores)], schema)`` (a test checks
    it) but cheaper: columns that are Frame arrays of the same name are taken
    as they are. A column it does not know sends the whole table down the
    general path.
    """
    frame = scores.frame
    n = frame.n
    arrays = []
    for f in schema:
        name = f.name
        if name == "step":
            array = pa.array(np.full(n, frame.step, dtype=np.int32), type=f.type)
        elif name == "time":
            array = pa.array(np.full(n, frame.time, dtype=np.float64), type=f.type)
        elif name == "agent_id":
            ids = pa.array(frame.agent_id, type=pa.string())
            array = pa.DictionaryArray.from_arrays(pa.array(np.arange(n, dtype=np.int32)), ids)
        elif name == "kind":
            array = pa.DictionaryArray.from_arrays(
                pa.array(frame.kind.astype(np.int32)), _KIND_DICTIONARY
            )
        elif name == "field_total" and "field" in scores.measures:
            array = pa.array(scores.ego_totals("field"), type=f.type)
        else:
            values = getattr(frame, name, None)
            if not isinstance(values, np.ndarray) or values.shape != (n,):
                return build_table([agents_columns(scores)], schema)
            if pa.types.is_dictionary(f.type):
                array = pa.array(values, type=pa.string()).dictionary_encode()
            else:
                array = pa.array(values, type=f.type)
        if not array.type.equals(f.type):
            array = array.cast(f.type)
        arrays.append(array)
    return pa.Table.from_arrays(arrays, schema=schema)


def encode_ipc(table: pa.Table, metadata: dict[str, str] | None = None) -> bytes:
    """One Arrow IPC stream (schema + one record batch) as bytes."""
    if metadata:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


def decode_ipc(payload: bytes | memoryview) -> pa.Table:
    return pa.ipc.open_stream(pa.py_buffer(payload)).read_all()


# -- the sink ------------------------------------------------------------------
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


@dataclass
class _Step:
    scores: PairScores
    t_step: float  # wall clock (time.time) at hand-off


class ZenohSink:
    """Publishes every step of one run on ``risknet/<run_id>/...`` (module docstring)."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        *,
        scenario: str = "",
        alerts: Sequence[AlertRule] | None = None,
        queue_steps: int = 8,
        status_period_s: float = 1.0,
        budget: float | None = DEFAULT_BUDGET,
        pairs_schema_: pa.Schema | None = None,
        agents_schema: pa.Schema = AGENTS_SCHEMA,
    ) -> None:
        import zenoh

        from risknet.measures import COLUMNS

        self.session = session
        self.run_id = run_id
        self.scenario = scenario
        self.schemas = {
            "pairs": pairs_schema_ if pairs_schema_ is not None else pairs_schema(list(COLUMNS)),
            "agents": agents_schema,
        }
        self.units = json.dumps(column_metadata(self.schemas["pairs"].names))
        self.tracker = AlertTracker(
            default_alert_rules() if alerts is None else alerts, run_id=run_id
        )
        self.status_period_s = status_period_s
        arrow = zenoh.Encoding(ARROW_STREAM)
        as_json = zenoh.Encoding(JSON)
        drop = zenoh.CongestionControl.DROP
        self._publishers = {
            topic: session.declare_publisher(
                key(run_id, topic), encoding=enc, congestion_control=drop
            )
            for topic, enc in (
                ("pairs", arrow),
                ("agents", arrow),
                ("alerts", as_json),
                ("status", as_json),
            )
        }
        self._matching = {}
        self._listeners = []
        for topic in TABLE_TOPICS:
            publisher = self._publishers[topic]
            self._matching[topic] = _matching(publisher)

            def on_matching(status, topic=topic) -> None:
                self._matching[topic] = bool(status.matching)

            self._listeners.append(publisher.declare_matching_listener(on_matching))
        self._arrow, self._json = arrow, as_json
        # Hand-off to the publisher thread.
        self._cond = threading.Condition()
        self._steps: collections.deque[_Step] = collections.deque()
        self._messages: collections.deque[tuple[str, dict]] = collections.deque(maxlen=10_000)
        self._queries: collections.deque = collections.deque(maxlen=1_000)
        self.queue_steps = max(1, int(queue_steps))
        self._stop = False
        self._latest: _Step | None = None
        self._state_cache: dict[str, tuple[int, bytes]] = {}
        # Figures (read with stats()).
        self.steps = 0
        self.dropped_steps = 0
        self.published = collections.Counter()
        self.skipped = collections.Counter()  # table steps not encoded: nobody subscribed
        self.over_budget = collections.Counter()  # table steps skipped: over the CPU budget
        self.put_cpu_s = 0.0
        self.budget = None if budget is None or budget >= 1 else float(budget)
        self._allowance = BUDGET_BURST_S
        self._budget_clock = wallclock.perf_counter()
        self.errors = collections.Counter()
        self.queries = 0
        self.write_s = 0.0
        self.encode_s = 0.0
        self.put_s = 0.0
        self.bytes_out = 0
        self._started = wallclock.perf_counter()
        self._started_at = datetime.now(UTC).isoformat(timespec="seconds")
        self._next_status_time = 0.0
        self._last_status = (self._started, 0)
        self._closed = False
        self._queryable = session.declare_queryable(
            key(run_id, "state/**"), self._on_query, complete=True
        )
        self._thread = threading.Thread(target=self._work, name=f"zenoh-{run_id}", daemon=True)
        self._thread.start()
        self._token = session.liveliness().declare_token(key(run_id, "alive"))

    # -- stepping thread -------------------------------------------------------
    def write(self, state: StepState, scores: PairScores) -> None:
        t0 = wallclock.thread_time()  # CPU: wall time here mostly measures other load
        item = _Step(scores, wallclock.time())
        alerts = self.tracker.update(scores) if self.tracker.rules else []
        frame = scores.frame
        self.steps += 1
        status = None
        if frame.time + 1e-9 >= self._next_status_time:
            status = self._status(frame.step, frame.time, frame.n, scores.pairs.size, "running")
            self._next_status_time = (
                math.floor(frame.time / self.status_period_s + 1e-9) + 1
            ) * self.status_period_s
        # Tables go to the publisher thread only while someone subscribes to them;
        # the latest step is kept for state queries either way.
        wanted = any(self._matching.values())
        with self._cond:
            self._latest = item
            if wanted:
                if len(self._steps) >= self.queue_steps:
                    self._steps.popleft()
                    self.dropped_steps += 1
                self._steps.append(item)
            for alert in alerts:
                self._messages.append(("alerts", alert))
            if status is not None:
                self._messages.append(("status", status))
            if wanted or alerts or status is not None:
                self._cond.notify()
        self.write_s += wallclock.thread_time() - t0

    def _status(self, step: int, sim_time: float, agents: int, pairs: int, status: str) -> dict:
        now = wallclock.perf_counter()
        last_t, last_step = self._last_status
        rate = (self.steps - last_step) / (now - last_t) if now > last_t and self.steps else 0.0
        self._last_status = (now, self.steps)
        elapsed = now - self._started
        return {
            "run_id": self.run_id,
            "scenario": self.scenario,
            "status": status,
            "step": step,
            "time": round(sim_time, 6),
            "wall_time": datetime.now(UTC).isoformat(timespec="milliseconds"),
            "started_at": self._started_at,
            "elapsed_s": round(elapsed, 3),
            "agents": agents,
            "pairs": pairs,
            "steps_per_s": round(rate, 2),
            "realtime_factor": round(sim_time / elapsed, 2) if elapsed > 0 else None,
            "active_alerts": self.tracker.open_alerts,
            "alerts_suppressed": self.tracker.suppressed,
            "live": {
                "published": dict(self.published),
                "dropped_steps": self.dropped_steps,
                "skipped_over_budget": dict(self.over_budget),
            },
        }

    # -- zenoh thread ------------------------------------------------------------
    def _on_query(self, query) -> None:
        # Runs on a zenoh thread: never encode or block here, hand it over.
        with self._cond:
            self._queries.append(query)
            self._cond.notify()

    # -- publisher thread --------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._cond:
                while not (self._steps or self._messages or self._queries or self._stop):
                    self._cond.wait()
                step = self._steps.popleft() if self._steps else None
                messages = list(self._messages)
                self._messages.clear()
                queries = list(self._queries)
                self._queries.clear()
                stop = self._stop and step is None and not messages and not queries
            if stop:
                return
            for topic, message in messages:
                self._put(topic, json.dumps(message, separators=(",", ":")).encode(), None)
            while queries:
                self._answer(queries.pop(0))
            if step is not None:
                self._publish_step(step)

    def _publish_step(self, step: _Step) -> None:
        frame = step.scores.frame
        for topic in TABLE_TOPICS:
            if not self._matching.get(topic, True):
                self.skipped[topic] += 1
                continue
            if not self._within_budget():
                self.over_budget[topic] += 1
                continue
            t0 = wallclock.thread_time()
            payload = self._encode(topic, step.scores)
            t1 = wallclock.thread_time()
            attachment = {"step": frame.step, "time": frame.time, "t_step": step.t_step}
            self._put(topic, payload, attachment)
            t2 = wallclock.thread_time()
            self.encode_s += t1 - t0
            self.put_cpu_s += t2 - t1
            self._allowance -= t2 - t0

    def _within_budget(self) -> bool:
        """Token bucket: the publisher's CPU may use ``budget`` of the run's wall time."""
        if self.budget is None:
            return True
        now = wallclock.perf_counter()
        self._allowance = min(
            self._allowance + (now - self._budget_clock) * self.budget, BUDGET_BURST_S
        )
        self._budget_clock = now
        return self._allowance > 0

    def _encode(self, table: str, scores: PairScores) -> bytes:
        frame = scores.frame
        if table == "pairs":
            arrow = pairs_arrow(scores, self.schemas["pairs"])
        else:
            arrow = agents_arrow(scores, self.schemas["agents"])
        metadata = {
            "risknet.run_id": self.run_id,
            "risknet.table": table,
            "risknet.step": str(frame.step),
            "risknet.time": repr(float(frame.time)),
        }
        if table == "pairs":
            metadata["risknet.columns"] = self.units
        return encode_ipc(arrow, metadata)

    def _put(self, topic: str, payload: bytes, attachment: dict | None) -> float:
        """Put one message; returns the seconds the put took."""
        t0 = wallclock.perf_counter()
        try:
            if attachment is not None:
                attachment["t_pub"] = wallclock.time()
                self._publishers[topic].put(
                    payload, attachment=json.dumps(attachment, separators=(",", ":")).encode()
                )
            else:
                self._publishers[topic].put(payload)
            self.published[topic] += 1
            self.bytes_out += len(payload)
        except Exception:
            self.errors[topic] += 1
        took = wallclock.perf_counter() - t0
        self.put_s += took
        return took

    def _answer(self, query) -> None:
        """Reply with the latest step's tables (pairs by default); see the module docstring."""

        self.queries += 1
        base = key(self.run_id, "state")
        # Leaving the with block finalizes the query (the querier stops waiting).
        with query, contextlib.suppress(Exception):
            self._reply(query, base)

    def _reply(self, query, base: str) -> None:
        import zenoh

        try:
            with self._cond:
                latest = self._latest
            if latest is None:
                query.reply_err(json.dumps({"error": "no step yet", "run_id": self.run_id}))
                return
            requested = self._requested_tables(query, base)
            if not requested:
                query.reply_err(
                    json.dumps({"error": "unknown table", "tables": list(STATE_TABLES)})
                )
                return
            query_key = query.key_expr
            on_base = query_key.intersects(zenoh.KeyExpr(base))
            frame = latest.scores.frame
            for table in requested:
                cached = self._state_cache.get(table)
                if cached is None or cached[0] != frame.step:
                    t0 = wallclock.thread_time()
                    cached = (frame.step, self._encode(table, latest.scores))
                    self.encode_s += wallclock.thread_time() - t0
                    self._state_cache[table] = cached
                reply_key = base if on_base else f"{base}/{table}"
                attachment = {"step": frame.step, "time": frame.time, "table": table}
                query.reply(
                    reply_key,
                    cached[1],
                    encoding=self._arrow,
                    attachment=json.dumps(attachment, separators=(",", ":")).encode(),
                )
        except Exception:
            self.errors["state"] += 1

    @staticmethod
    def _requested_tables(query, base: str) -> list[str]:
        import zenoh

        asked = query.parameters.get("table")
        if asked:
            names = [t.strip() for t in asked.split(",") if t.strip()]
            if names == ["all"]:
                return list(STATE_TABLES)
            return names if all(n in STATE_TABLES for n in names) else []
        query_key = query.key_expr
        if query_key.intersects(zenoh.KeyExpr(base)):
            return ["pairs"]
        return [t for t in STATE_TABLES if query_key.intersects(zenoh.KeyExpr(f"{base}/{t}"))]

    # -- end ---------------------------------------------------------------------
    def close(self, status: str = "completed") -> None:
        if self._closed:
            return
        self._closed = True
        try:
            with self._cond:
                latest = self._latest
            if latest is not None:
                frame = latest.scores.frame
                final = self.tracker.finish(frame)
                summary = self._status(
                    frame.step, frame.time, frame.n, latest.scores.pairs.size, status
                )
            else:
                final, summary = [], self._status(0, 0.0, 0, 0, status)
            summary["final"] = True
            with self._cond:
                for alert in final:
                    self._messages.append(("alerts", alert))
                self._messages.append(("status", summary))
                self._stop = True
                self._cond.notify()
            self._thread.join(timeout=10.0)
        finally:
            for entity in (self._queryable, *self._listeners, *self._publishers.values()):
                with contextlib.suppress(Exception):
                    entity.undeclare()
            # The token goes last: when it disappears, everything has been sent.
            with contextlib.suppress(Exception):
                self._token.undeclare()
            folder = os.environ.get(STATS_ENV)
            if folder:  # for benchmarks: the sink's own figures, one JSON file per run
                with contextlib.suppress(OSError):
                    Path(folder).mkdir(parents=True, exist_ok=True)
                    (Path(folder) / f"{self.run_id}.json").write_text(json.dumps(self.stats()))

    def stats(self) -> dict:
        """What the sink did: counts, drops and its own cost (stepping thread and publisher)."""
        return {
            "steps": self.steps,
            "published": dict(self.published),
            "skipped_no_subscriber": dict(self.skipped),
            "skipped_over_budget": dict(self.over_budget),
            "budget": self.budget,
            "dropped_steps": self.dropped_steps,
            "errors": dict(self.errors),
            "queries": self.queries,
            "alerts_raised": self.tracker.raised,
            "bytes_out": self.bytes_out,
            "write_cpu_us_per_step": 1e6 * self.write_s / max(1, self.steps),
            "encode_cpu_us_per_step": 1e6 * self.encode_s / max(1, self.steps),
            "put_us_per_step": 1e6 * self.put_s / max(1, self.steps),
            "put_cpu_us_per_step": 1e6 * self.put_cpu_s / max(1, self.steps),
        }


def _matching(publisher) -> bool:
    try:
        status = publisher.matching_status
    except Exception:
        return True
    return bool(getattr(status, "matching", status))


def zenoh_sink_factory(bus: LiveBus, options: LiveOptions, created: list | None = None):
    """A sink factory for :func:`bridge.run.execute_run`; ``created`` collects the sinks."""

    def factory(context: RunContext) -> ZenohSink:
        sink = ZenohSink(
            bus.session,
            context.run_id,
            scenario=context.spec.scenario,
            alerts=options.alerts,
            queue_steps=options.queue_steps,
            status_period_s=options.status_period_s,
            budget=options.budget,
        )
        if created is not None:
            created.append(sink)
        return sink

    return factory


__all__ = [
    "ARROW_STREAM",
    "DEFAULT_PORT",
    "AlertRule",
    "AlertTracker",
    "LiveBus",
    "LiveOptions",
    "ZenohConfigError",
    "ZenohSink",
    "ZenohUnavailable",
    "decode_ipc",
    "default_alert_rules",
    "default_endpoint",
    "encode_ipc",
    "key",
    "pairs_arrow",
    "zenoh_config",
    "zenoh_sink_factory",
]


def live_options_from_args(args) -> LiveOptions:
    """Validate the Zenoh options (ZenohConfigError on bad input, before anything runs)."""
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
    )


def open_bus(options: LiveOptions) -> LiveBus | None:
    if not options.enabled:
        return None
    return LiveBus.open(
        connect=options.connect,
        listen=options.listen,
        config_file=options.config_file,
        require=options.require,
    )
