"""``risknet subscribe``: the live terminal view of the riskiest pairs, or JSON lines."""

from __future__ import annotations

import collections
import json
import math
import sys
import time as wallclock
from dataclasses import dataclass

import numpy as np

from bridge.cli.common import UserError, make_console
from bridge.live.options import (
    ZenohConfigError,
    default_endpoint,
)
from bridge.live.subscriber import (
    LiveMessage,
    RiskSubscriber,
    higher_is_riskier,
    risk_columns,
    top_rows,
)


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
        if msg.undecodable:  # not what its key and encoding say (anyone may put there)
            self.counts["undecodable"] += 1
            return
        view = self.run(msg.run_id)
        view.messages += 1
        data = msg.data()
        if msg.topic == "alive" and isinstance(data, dict):
            view.alive = bool(data.get("alive"))
            if view.alive:  # (again: a run restarted under the same id)
                view.final, view.gone_at = False, None
            else:
                view.gone_at = now
        elif msg.topic == "status" and isinstance(data, dict):
            view.status = data
            if view.alive is None:
                view.alive = True
            if data.get("final"):
                view.final = True
                view.gone_at = view.gone_at or now
            elif view.final:  # running again: a run restarted under the same id
                view.final, view.gone_at, view.alive = False, None, True
        elif msg.topic == "alerts" and isinstance(data, dict):
            self.alerts.appendleft(data)
        elif msg.topic == "pairs" and msg.is_table:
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


def _json_line(msg: LiveMessage, top: int | None, sort: str) -> str:
    head = {
        "key": msg.key,
        "run_id": msg.run_id,
        "topic": msg.topic,
        "received_at": round(msg.received_at, 6),
    }
    if msg.latency_s is not None:
        head["latency_ms"] = round(1e3 * msg.latency_s, 3)
    if msg.undecodable:
        head["encoding"] = msg.encoding
        head["undecodable_bytes"] = len(msg.payload)
        return json.dumps(head)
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


def _runs_table(watch: _Watch):
    from rich.markup import escape
    from rich.table import Table

    runs = Table(title="Runs", title_justify="left", expand=False)
    for col in ("run", "alive", "step", "sim t [s]", "agents", "pairs", "steps/s", "alerts"):
        runs.add_column(escape(col))  # '[s]' is not markup
    for view in sorted(watch.runs.values(), key=lambda v: v.run_id):
        s = view.status or {}
        alive = {True: "[green]alive[/green]", False: "[dim]gone[/dim]", None: "?"}[view.alive]
        if view.final:
            alive = f"[dim]{s.get('status', 'done')}[/dim]"
        figures = ("step", "time", "agents", "pairs", "steps_per_s", "active_alerts")
        runs.add_row(view.run_id, alive, *(_fmt(s.get(k)) for k in figures))
    return runs


def _pairs_table(watch: _Watch, top: int, sort: str, columns):
    """The top-N pairs of every run's latest step, merged and ranked by ``sort``."""
    from rich.markup import escape
    from rich.table import Table

    rows = []
    shown: list[str] = []
    for view in watch.runs.values():
        if view.pairs is None:
            continue
        table = view.pairs.table()
        cols = columns or [sort, *[c for c in risk_columns(table) if c != sort]][:5]
        shown = shown or [c for c in cols if c in table.column_names]
        higher = higher_is_riskier(table, sort)
        for record in top_rows(table, sort, top).to_pylist():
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
        pairs.add_column(escape(col))  # '[s]' is not markup
    for run_id, t, r, _ in rows[:top]:
        pairs.add_row(
            run_id,
            _fmt(t),
            str(r.get("ego_id")),
            str(r.get("other_id")),
            f"{r.get('ego_kind')}/{r.get('other_kind')}",
            *[_fmt(r.get(c)) for c in shown],
        )
    return pairs


def _alerts_table(watch: _Watch):
    from rich.markup import escape
    from rich.table import Table

    alerts = Table(title="Alerts (newest first)", title_justify="left")
    for col in ("t [s]", "run", "event", "rule", "value", "pair"):
        alerts.add_column(escape(col))  # '[s]' is not markup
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
    return alerts


def _render(watch: _Watch, sub: RiskSubscriber, top: int, sort: str, columns):
    from rich.console import Group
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
    return Group(header, _runs_table(watch), _pairs_table(watch, top, sort, columns),
                 _alerts_table(watch))  # fmt: skip


def cmd_subscribe(args) -> int:
    """``risknet subscribe``: the live view, or JSON lines with ``--json``."""
    try:
        return _subscribe(args)
    except ZenohConfigError as exc:
        raise UserError(str(exc)) from None


def _subscribe(args) -> int:
    connect = args.connect
    if connect is None and not args.listen and not args.zenoh_config:
        connect = [default_endpoint()]
    if args.top is not None and args.top <= 0:
        raise ZenohConfigError(f"--top expects a positive integer, got {args.top}")
    columns = [c.strip() for c in args.columns.split(",")] if args.columns else None
    _check_measures(args.sort, columns)
    sub = RiskSubscriber(
        args.keyexpr,
        connect=connect or (),
        listen=args.listen,
        config_file=args.zenoh_config,
        max_pending=4096 if args.json else 1024,
    )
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


def _check_measures(sort: str, columns) -> None:
    """--sort and --columns name measure columns of the pairs table (an unknown one used
    to leave the rows unranked, or the view without the column, silently)."""
    from risknet.measures import COLUMNS

    for option, names in (("--sort", [sort]), ("--columns", columns or [])):
        unknown = [name for name in names if name not in COLUMNS]
        if unknown:
            raise ZenohConfigError(
                f"{option}: unknown measure {', '.join(map(repr, unknown))}; "
                f"known: {', '.join(COLUMNS)}"
            )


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
        if not sub.pending:
            out.flush()
        if args.until_done and watch.done():
            return
    out.flush()


def _view_loop(sub: RiskSubscriber, watch: _Watch, args, deadline, columns) -> None:
    from rich.live import Live

    top = args.top or 10
    # Off a terminal (logs, pipes) rich would squeeze the tables into 80 columns.
    console = make_console(sys.stdout, width=160)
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
