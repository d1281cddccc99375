"""Watch live risk: a Python API for your own code, and the ``risknet subscribe`` view.

Python::

    from bridge.subscribe import RiskSubscriber

    with RiskSubscriber("risknet/**", connect=["tcp/127.0.0.1:7448"]) as sub:
        for msg in sub.messages(topics={"pairs"}):
            pairs = msg.table()          # pyarrow.Table, the Parquet columns
            df = msg.to_pandas()         # or pandas
            print(msg.run_id, msg.step, msg.time, len(df), df["field"].max())

Messages wait in a bounded buffer (``max_pending``, default 256); when your
loop is slower than the run, the oldest are dropped (``sub.dropped`` counts
them) and the run is never slowed down. ``sub.query_state(run_id)`` asks a
run for its latest step, ``sub.alive_runs()`` lists the runs alive now.

Zenoh callbacks run on Zenoh's own threads; here they only append the sample
to the buffer. Decoding happens in your thread when you call
:meth:`LiveMessage.table`.
"""

from __future__ import annotations

import collections
import json
import math
import sys
import threading
import time as wallclock
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from bridge.live import (
    ARROW_STREAM,
    KEY_PREFIX,
    ZenohConfigError,
    check_endpoints,
    decode_ipc,
    default_endpoint,
    key,
    zenoh_config,
)
from bridge.live_options import (
    DEFAULT_KEYEXPR,  # noqa: E402
    add_subscribe_arguments,  # noqa: F401
)


def parse_key(key_expr: str) -> tuple[str, str]:
    """``risknet/<run_id>/<topic>`` -> ``(run_id, topic)`` (topic may have sub-keys)."""
    parts = str(key_expr).split("/")
    if len(parts) < 3 or parts[0] != KEY_PREFIX:
        return "", str(key_expr)
    return parts[1], "/".join(parts[2:])


@dataclass
class LiveMessage:
    """One received sample, decoded on demand."""

    key: str
    run_id: str
    topic: str  # pairs, agents, alerts, status, alive, state/...
    encoding: str
    payload: bytes
    received_at: float  # time.time() when Zenoh handed it over
    attachment: dict | None = None
    _table: pa.Table | None = field(default=None, repr=False)
    _data: object = field(default=None, repr=False)

    @property
    def is_table(self) -> bool:
        return self.encoding.startswith(ARROW_STREAM)

    def table(self) -> pa.Table:
        """The step's table (pairs or agents), with the Parquet columns."""
        if not self.is_table:
            raise ValueError(f"{self.key} carries {self.encoding or 'no encoding'}, not a table")
        if self._table is None:
            self._table = decode_ipc(self.payload)
        return self._table

    def to_pandas(self):
        return self.table().to_pandas()

    def data(self):
        """The JSON body of alerts and status messages (and ``{"alive": ...}`` events)."""
        if self._data is None:
            self._data = json.loads(self.payload) if self.payload else None
        return self._data

    @property
    def step(self) -> int | None:
        if self.attachment and "step" in self.attachment:
            return int(self.attachment["step"])
        if not self.is_table and isinstance(self.data(), dict):
            return self.data().get("step")
        return None

    @property
    def time(self) -> float | None:
        if self.attachment and "time" in self.attachment:
            return float(self.attachment["time"])
        if not self.is_table and isinstance(self.data(), dict):
            return self.data().get("time")
        return None

    @property
    def sent_at(self) -> float | None:
        """Wall clock (time.time) when the run put it on the wire."""
        return None if not self.attachment else self.attachment.get("t_pub")

    @property
    def latency_s(self) -> float | None:
        """Put to hand-over here, in seconds (both clocks of one machine, or synchronised)."""
        sent = self.sent_at
        return None if sent is None else self.received_at - sent


def _message_from_sample(sample, received_at: float) -> LiveMessage:
    key_text = str(sample.key_expr)
    run_id, topic = parse_key(key_text)
    attachment = None
    if sample.attachment is not None:
        try:
            attachment = json.loads(sample.attachment.to_bytes())
        except ValueError:
            attachment = None
    return LiveMessage(
        key=key_text,
        run_id=run_id,
        topic=topic,
        encoding=str(sample.encoding),
        payload=sample.payload.to_bytes(),
        received_at=received_at,
        attachment=attachment,
    )


def _liveliness_keyexpr(keyexpr: str) -> str:
    parts = keyexpr.split("/")
    run = parts[1] if len(parts) >= 2 and parts[0] == KEY_PREFIX and parts[1] != "**" else "*"
    return key(run, "alive")


class RiskSubscriber:
    """Subscribe to ``keyexpr`` (default ``risknet/**``) and hand over decoded messages.

    Connects to ``connect`` (default: the run's default endpoint on this
    machine), or listens on ``listen`` so runs can ``--connect`` to it, or uses
    a Zenoh JSON5 config file; or pass an open ``session``. Run liveliness
    (``risknet/<run>/alive``) arrives as messages of topic ``alive`` with
    ``data() == {"alive": True|False}``.
    """

    def __init__(
        self,
        keyexpr: str = DEFAULT_KEYEXPR,
        *,
        connect: Sequence[str] | None = None,
        listen: Sequence[str] = (),
        config_file: str | Path | None = None,
        session=None,
        max_pending: int = 256,
        liveliness: bool = True,
    ) -> None:
        import zenoh

        self.keyexpr = keyexpr
        try:
            zenoh.KeyExpr(keyexpr)
        except Exception:
            raise ZenohConfigError(f"{keyexpr!r} is not a Zenoh key expression") from None
        self._own_session = session is None
        if session is None:
            if connect is None:
                connect = () if (listen or config_file) else (default_endpoint(),)
            check_endpoints("--connect", connect)
            check_endpoints("--listen", listen)
            self.connect, self.listen = list(connect), list(listen)
            try:
                session = zenoh.open(
                    zenoh_config(connect=connect, listen=listen, config_file=config_file)
                )
            except ZenohConfigError:
                raise
            except Exception as exc:
                from bridge.live import _one_line

                raise ZenohConfigError(f"zenoh: cannot open a session ({_one_line(exc)})") from None
        else:
            self.connect, self.listen = list(connect or ()), list(listen)
        self.session = session
        self.max_pending = max(1, int(max_pending))
        self._cond = threading.Condition()
        self._pending: collections.deque = collections.deque()
        self.dropped = 0
        self.received = 0
        self._alive: dict[str, bool] = {}
        self._closed = False
        self._subscriber = session.declare_subscriber(keyexpr, self._on_sample)
        self._alive_subscriber = None
        if liveliness:
            self._alive_subscriber = session.liveliness().declare_subscriber(
                _liveliness_keyexpr(keyexpr), self._on_alive, history=True
            )

    # Zenoh threads: append and return, never block.
    def _on_sample(self, sample) -> None:
        self._push(sample, wallclock.time())

    def _on_alive(self, sample) -> None:
        import zenoh

        run_id, _ = parse_key(str(sample.key_expr))
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            self._alive[run_id] = alive
        self._push(("alive", str(sample.key_expr), alive), wallclock.time())

    def _push(self, item, received_at: float) -> None:
        with self._cond:
            if len(self._pending) >= self.max_pending:
                self._pending.popleft()
                self.dropped += 1
            self._pending.append((item, received_at))
            self.received += 1
            self._cond.notify()

    # User's thread.
    def recv(self, timeout: float | None = None) -> LiveMessage | None:
        """The next message, or None after ``timeout`` seconds without one."""
        deadline = None if timeout is None else wallclock.monotonic() + timeout
        with self._cond:
            while not self._pending:
                if self._closed:
                    return None
                remaining = None if deadline is None else deadline - wallclock.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining if remaining is not None else 0.5)
            item, received_at = self._pending.popleft()
        if isinstance(item, tuple) and item and item[0] == "alive":
            _, key_text, alive = item
            run_id, topic = parse_key(key_text)
            return LiveMessage(
                key=key_text,
                run_id=run_id,
                topic=topic,
                encoding="application/json",
                payload=json.dumps({"alive": alive}).encode(),
                received_at=received_at,
            )
        return _message_from_sample(item, received_at)

    def messages(
        self, timeout: float | None = None, topics: Iterable[str] | None = None
    ) -> Iterator[LiveMessage]:
        """Messages as they come; stops after ``timeout`` seconds without one (None: never)."""
        wanted = None if topics is None else set(topics)
        while True:
            message = self.recv(timeout)
            if message is None:
                return
            if wanted is None or message.topic in wanted:
                yield message

    __iter__ = messages

    def alive_runs(self) -> list[str]:
        """Runs whose liveliness token is present now (as seen by this subscriber)."""
        with self._cond:
            return sorted(run for run, alive in self._alive.items() if alive)

    def query_state(self, run_id: str, table: str = "pairs", timeout: float = 5.0) -> pa.Table:
        """The latest step of a run (``pairs`` or ``agents``), asked with a Zenoh query."""
        import zenoh

        replies = self.session.get(
            key(run_id, f"state/{table}"),
            timeout=timeout,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        errors = []
        for reply in replies:
            if reply.ok is not None:
                return decode_ipc(reply.ok.payload.to_bytes())
            errors.append(reply.err.payload.to_string())
        raise LookupError(f"no state from run {run_id}: {'; '.join(errors) or 'no reply'}")

    def close(self) -> None:
        if self._closed:
            return
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for entity in (self._subscriber, self._alive_subscriber):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:
                    pass
        if self._own_session:
            try:
                self.session.close()
            except Exception:
                pass

    def __enter__(self) -> RiskSubscriber:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- the terminal command ------------------------------------------------------
@dataclass
class _RunView:
    run_id: str
    alive: bool | None = None
    status: dict | None = None
    pairs: LiveMessage | None = None
    messages: int = 0
    final: bool = False
    gone_at: float | None = None


class _Watch:
    """What the view and the JSON printer keep: runs, alerts, rates, latencies."""

    def __init__(self) -> None:
        self.runs: dict[str, _RunView] = {}
        self.alerts: collections.deque = collections.deque(maxlen=10)
        self.arrivals: collections.deque = collections.deque()  # (t, bytes) of the last 5 s
        self.latencies: collections.deque = collections.deque(maxlen=5000)
        self.counts: collections.Counter = collections.Counter()
        self.started = wallclock.monotonic()

    def run(self, run_id: str) -> _RunView:
        view = self.runs.get(run_id)
        if view is None:
            view = self.runs[run_id] = _RunView(run_id)
        return view

    def add(self, msg: LiveMessage) -> None:
        now = wallclock.monotonic()
        self.counts[msg.topic] += 1
        self.arrivals.append((now, len(msg.payload)))
        while self.arrivals and self.arrivals[0][0] < now - 5.0:
            self.arrivals.popleft()
        if msg.latency_s is not None:
            self.latencies.append(msg.latency_s)
        view = self.run(msg.run_id)
        view.messages += 1
        if msg.topic == "alive":
            view.alive = bool(msg.data()["alive"])
            if not view.alive:
                view.gone_at = now
        elif msg.topic == "status":
            view.status = msg.data()
            if view.alive is None:
                view.alive = True
            if view.status.get("final"):
                view.final = True
                view.gone_at = view.gone_at or now
        elif msg.topic == "alerts":
            self.alerts.appendleft(msg.data())
        elif msg.topic == "pairs":
            view.pairs = msg

    def rate(self) -> tuple[float, float]:
        if not self.arrivals:
            return 0.0, 0.0
        span = max(1e-3, min(5.0, wallclock.monotonic() - self.started))
        return len(self.arrivals) / span, sum(b for _, b in self.arrivals) / span

    def latency_ms(self) -> tuple[float, float] | None:
        if not self.latencies:
            return None
        values = np.fromiter(self.latencies, dtype=np.float64) * 1e3
        return float(np.percentile(values, 50)), float(np.percentile(values, 99))

    def done(self, linger_s: float = 0.5) -> bool:
        """Every run seen has finished, and ``linger_s`` passed for stragglers."""
        if not self.runs:
            return False
        now = wallclock.monotonic()
        return all(
            (v.final or v.alive is False) and v.gone_at is not None and now - v.gone_at > linger_s
            for v in self.runs.values()
        )


def _direction(table: pa.Table, column: str) -> bool:
    """True if a larger value of ``column`` is riskier (from the run's schema metadata)."""
    meta = (table.schema.metadata or {}).get(b"risknet.columns")
    if meta:
        info = json.loads(meta).get(column)
        if info is not None and info.get("higher_is_riskier") is not None:
            return bool(info["higher_is_riskier"])
    return True


def _risk_columns(table: pa.Table) -> list[str]:
    meta = (table.schema.metadata or {}).get(b"risknet.columns")
    if not meta:
        return [f.name for f in table.schema if pa.types.is_floating(f.type)]
    info = json.loads(meta)
    return [
        name
        for name in table.column_names
        if name in info and info[name].get("higher_is_riskier") is not None
    ]


def top_rows(table: pa.Table, column: str, n: int | None) -> pa.Table:
    """The ``n`` riskiest rows by ``column`` (NaN last), riskiest first."""
    if column not in table.column_names or table.num_rows == 0:
        return table if n is None else table.slice(0, n)
    values = table.column(column).to_numpy(zero_copy_only=False).astype(np.float64)
    key_values = -values if _direction(table, column) else values
    key_values = np.where(np.isnan(key_values), np.inf, key_values)
    if n is not None and n < len(key_values):
        idx = np.argpartition(key_values, n - 1)[:n]
        idx = idx[np.argsort(key_values[idx], kind="stable")]
    else:
        idx = np.argsort(key_values, kind="stable")
    return table.take(pa.array(idx))


def _json_line(msg: LiveMessage, top: int | None, sort: str) -> str:
    head = {
        "key": msg.key,
        "run_id": msg.run_id,
        "topic": msg.topic,
        "received_at": round(msg.received_at, 6),
    }
    if msg.latency_s is not None:
        head["latency_ms"] = round(1e3 * msg.latency_s, 3)
    if msg.is_table:
        table = msg.table()
        head["step"], head["time"], head["rows"] = msg.step, msg.time, table.num_rows
        if top is not None:
            table = top_rows(table, sort, top)
        # pandas writes NaN and infinity as null: JSON has neither.
        records = table.to_pandas().to_json(orient="records", double_precision=6)
        return json.dumps(head)[:-1] + ', "data": ' + records + "}"
    head["data"] = msg.data()
    return json.dumps(head, allow_nan=False, default=str)


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if math.isnan(value):
            return ""
        if math.isinf(value):
            return "inf"
        if abs(value) >= 1000:
            return f"{value:,.0f}"
        return f"{value:.3g}"
    return str(value)


def _render(watch: _Watch, sub: RiskSubscriber, top: int, sort: str, columns):
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    msgs, bps = watch.rate()
    lat = watch.latency_ms()
    where = ", ".join(sub.connect + sub.listen) or "config"
    header = Text.assemble(
        ("risknet subscribe ", "bold"),
        f"{sub.keyexpr}  via {where}   ",
        f"{msgs:,.0f} msg/s  {bps / 1e6:.2f} MB/s   ",
        f"latency p50 {lat[0]:.1f} ms  p99 {lat[1]:.1f} ms   " if lat else "latency -   ",
        f"dropped here {sub.dropped}",
    )
    runs = Table(title="Runs", title_justify="left", expand=False)
    for col in ("run", "alive", "step", "sim t [s]", "agents", "pairs", "steps/s", "alerts"):
        runs.add_column(col)
    for view in sorted(watch.runs.values(), key=lambda v: v.run_id):
        s = view.status or {}
        alive = {True: "[green]alive[/green]", False: "[dim]gone[/dim]", None: "?"}[view.alive]
        if view.final:
            alive = f"[dim]{s.get('status', 'done')}[/dim]"
        runs.add_row(
            view.run_id,
            alive,
            _fmt(s.get("step")),
            _fmt(s.get("time")),
            _fmt(s.get("agents")),
            _fmt(s.get("pairs")),
            _fmt(s.get("steps_per_s")),
            _fmt(s.get("active_alerts")),
        )
    # Top-N pairs of every run's latest step, merged.
    rows = []
    shown: list[str] = []
    for view in watch.runs.values():
        if view.pairs is None:
            continue
        table = view.pairs.table()
        cols = columns or [sort, *[c for c in _risk_columns(table) if c != sort]][:5]
        shown = shown or [c for c in cols if c in table.column_names]
        best = top_rows(table, sort, top)
        higher = _direction(table, sort)
        for record in best.to_pylist():
            rows.append((view.run_id, view.pairs.time, record, higher))
    if rows:
        higher = rows[0][3]

        def rank(r):
            v = r[2].get(sort)
            if v is None or (isinstance(v, float) and math.isnan(v)):
                return math.inf
            return -v if higher else v

        rows.sort(key=rank)
    pairs = Table(title=f"Top {top} pairs of the latest step by {sort}", title_justify="left")
    for col in ("run", "t [s]", "ego", "other", "kinds", *shown):
        pairs.add_column(col)
    for run_id, t, r, _ in rows[:top]:
        pairs.add_row(
            run_id,
            _fmt(t),
            str(r.get("ego_id")),
            str(r.get("other_id")),
            f"{r.get('ego_kind')}/{r.get('other_kind')}",
            *[_fmt(r.get(c)) for c in shown],
        )
    alerts = Table(title="Alerts (newest first)", title_justify="left")
    for col in ("t [s]", "run", "event", "rule", "value", "pair"):
        alerts.add_column(col)
    for a in watch.alerts:
        value = a.get("value") if a.get("event") == "raised" else a.get("peak")
        event = a.get("event", "")
        if event == "cleared":
            event += f" ({a.get('reason')}, {a.get('duration_s', 0):.1f} s)"
        alerts.add_row(
            _fmt(a.get("time")),
            str(a.get("run_id")),
            event,
            str(a.get("rule")),
            _fmt(value),
            f"{a.get('ego_id')} / {a.get('other_id')}",
        )
    return Group(header, runs, pairs, alerts)


def main(args) -> int:
    """``risknet subscribe``: the live view, or JSON lines with ``--json``."""
    connect = args.connect
    if connect is None and not args.listen and not args.zenoh_config:
        connect = [default_endpoint()]
    if args.top is not None and args.top <= 0:
        raise ZenohConfigError(f"--top expects a positive integer, got {args.top}")
    sub = RiskSubscriber(
        args.keyexpr,
        connect=connect or (),
        listen=args.listen,
        config_file=args.zenoh_config,
        max_pending=4096 if args.json else 1024,
    )
    columns = [c.strip() for c in args.columns.split(",")] if args.columns else None
    deadline = None if args.timeout is None else wallclock.monotonic() + args.timeout
    watch = _Watch()
    try:
        if args.json:
            _json_loop(sub, watch, args, deadline)
        else:
            _view_loop(sub, watch, args, deadline, columns)
    except KeyboardInterrupt:
        pass
    finally:
        sub.close()
        counts = ", ".join(f"{k} {v}" for k, v in sorted(watch.counts.items())) or "none"
        print(
            f"risknet subscribe: received {sum(watch.counts.values())} messages ({counts}); "
            f"{sub.dropped} dropped here (slow reader)",
            file=sys.stderr,
        )
    if not watch.runs:
        where = ", ".join([*sub.connect, *(f"listening on {ep}" for ep in sub.listen)])
        print(
            f"risknet subscribe: reached no run on {args.keyexpr} ({where or 'the config'}) "
            f"within {wallclock.monotonic() - watch.started:.0f} s; is a run publishing there?",
            file=sys.stderr,
        )
        return 1
    return 0


def _expired(deadline) -> bool:
    return deadline is not None and wallclock.monotonic() >= deadline


def _json_loop(sub: RiskSubscriber, watch: _Watch, args, deadline) -> None:
    out = sys.stdout
    while not _expired(deadline):
        msg = sub.recv(timeout=0.2)
        if msg is None:
            if args.until_done and watch.done():
                return
            continue
        watch.add(msg)
        out.write(_json_line(msg, args.top, args.sort) + "\n")
        if not sub._pending:
            out.flush()
        if args.until_done and watch.done():
            return
    out.flush()


def _view_loop(sub: RiskSubscriber, watch: _Watch, args, deadline, columns) -> None:
    from rich.console import Console
    from rich.live import Live

    top = args.top or 10
    # Off a terminal (logs, pipes) rich would squeeze the tables into 80 columns.
    console = Console(width=None if sys.stdout.isatty() else 160)
    with Live(console=console, refresh_per_second=4, transient=False) as live:
        next_draw = 0.0
        while not _expired(deadline):
            msg = sub.recv(timeout=0.1)
            if msg is not None:
                watch.add(msg)
            now = wallclock.monotonic()
            if now >= next_draw:
                live.update(_render(watch, sub, top, args.sort, columns))
                next_draw = now + 0.25
            if args.until_done and watch.done():
                break
        live.update(_render(watch, sub, top, args.sort, columns))


__all__ = ["LiveMessage", "RiskSubscriber", "parse_key", "top_rows"]
