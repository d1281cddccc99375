"""Live risk over Zenoh: the session a run publishes on, alerts, and the ZenohSink.

Key layout (``R`` is the run id, printed at start and stored in ``runs.parquet``)::

    risknet/R/pairs    one message per step: Arrow IPC stream of the step's pairs
    risknet/R/agents   one message per step: Arrow IPC stream of the step's agents
    risknet/R/alerts   JSON: a pair's measure crossed its alert level (raised / cleared)
    risknet/R/status   JSON, once per simulated second and once at the end (final)
    risknet/R/state    queryable: the latest step's pairs (``state/agents``, ``?table=``)
    risknet/R/alive    liveliness token, declared for the life of the run

Tables carry the same columns as the Parquet dataset (``bridge.store.tables``),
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
import json
import math
import threading
import time as wallclock
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa

from bridge.live.alerts import AlertRule, AlertTracker, default_alert_rules
from bridge.live.bus import LiveBus
from bridge.live.codec import (
    agents_arrow,
    column_metadata,
    encode_ipc,
    forecast_arrow,
    pairs_arrow,
)
from bridge.live.options import (
    ARROW_STREAM,
    DEFAULT_BUDGET,
    JSON,
    STATE_TABLES,
    TABLE_TOPICS,
    LiveOptions,
    key,
)
from bridge.store.tables import (
    AGENTS_SCHEMA,
    pairs_schema,
)
from risknet.frame import PairScores, ScoredSteps

if TYPE_CHECKING:
    import zenoh

    from bridge.sim.run import RunContext
    from bridge.sim.session import StepState

BUDGET_BURST_S = 0.05


@dataclass
class _Step:
    scores: PairScores
    t_step: float  # wall clock (time.time) at hand-off
    forecast: object | None = None  # the step's ModeForecast (bridge.sim.forecast)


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
        stats_dir: str | Path | None = None,
    ) -> None:
        from risknet.measures import COLUMNS

        self.session = session
        self.run_id = run_id
        self.scenario = scenario
        self.stats_dir = None if stats_dir is None else Path(stats_dir)
        self.schemas = {
            "pairs": pairs_schema_ if pairs_schema_ is not None else pairs_schema(list(COLUMNS)),
            "agents": agents_schema,
        }
        self.units = json.dumps(column_metadata(self.schemas["pairs"].names))
        self.tracker = AlertTracker(
            default_alert_rules() if alerts is None else alerts, run_id=run_id
        )
        self.status_period_s = status_period_s
        # What is declared on the session, undeclared by close (or below, if a later
        # declaration fails: the session outlives the sink, a campaign's runs share it).
        self._publishers: dict = {}
        self._listeners: list = []
        self._queryable = self._token = self._thread = None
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
        # fields merged into every status message (the real-time pacer's figures)
        self.status_extra: dict = {}
        try:
            self._declare_publishers()
            self._queryable = session.declare_queryable(
                key(run_id, "state/**"), self._on_query, complete=True
            )
            self._thread = threading.Thread(target=self._work, name=f"zenoh-{run_id}", daemon=True)
            self._thread.start()
            self._token = session.liveliness().declare_token(key(run_id, "alive"))
        except BaseException:
            self._closed = True
            self._release(join=True)
            raise

    def _declare_publishers(self) -> None:
        """One publisher per topic (DROP under congestion), and a matching listener on
        each table topic, so a table is encoded only while someone subscribes to it."""
        import zenoh

        arrow, as_json = zenoh.Encoding(ARROW_STREAM), zenoh.Encoding(JSON)
        drop = zenoh.CongestionControl.DROP
        topics = (
            *((topic, arrow) for topic in TABLE_TOPICS),
            ("alerts", as_json),
            ("status", as_json),
        )
        for topic, enc in topics:  # one at a time: a failure leaves the made ones listed
            self._publishers[topic] = self.session.declare_publisher(
                key(self.run_id, topic), encoding=enc, congestion_control=drop
            )
        self._matching = {}
        for topic in TABLE_TOPICS:
            publisher = self._publishers[topic]
            self._matching[topic] = _matching(publisher)

            def on_matching(status, topic=topic) -> None:
                self._matching[topic] = bool(status.matching)

            self._listeners.append(publisher.declare_matching_listener(on_matching))
        self._arrow, self._json = arrow, as_json

    def subscribed(self, topic: str) -> bool:
        """Whether some subscriber matches the table topic now (it is encoded only then)."""
        return bool(self._matching.get(topic))

    @property
    def queued_steps(self) -> int:
        """Steps handed over and not yet taken up by the publisher thread."""
        return len(self._steps)

    # -- stepping thread -------------------------------------------------------
    def write(self, state: StepState, scores: PairScores) -> None:
        self.write_steps((state,), ScoredSteps.of_one(scores))

    def write_steps(self, states: Sequence[StepState], batch: ScoredSteps) -> None:
        """Consecutive steps (one, or several scored together): alerts looked for in all
        of them at once, each step's own scores made only where a subscriber listens,
        or for the last step (state queries), and handed over under one lock."""
        t0 = wallclock.thread_time()  # CPU: wall time here mostly measures other load
        alerts = self.tracker.update_steps(batch) if self.tracker.rules else None
        messages: list[tuple[str, dict]] = []
        for k, frame in enumerate(batch.frames):
            self.steps += 1
            if alerts is not None:
                messages.extend(("alerts", alert) for alert in alerts[k])
            if frame.time + 1e-9 >= self._next_status_time:
                pairs = int(batch.pair_bounds[k + 1] - batch.pair_bounds[k])
                status = self._status(frame.step, frame.time, frame.n, pairs, "running")
                messages.append(("status", status))
                self._next_status_time = (
                    math.floor(frame.time / self.status_period_s + 1e-9) + 1
                ) * self.status_period_s
        # Tables go to the publisher thread only while someone subscribes to them;
        # the latest step is kept for state queries either way.
        now = wallclock.time()
        wanted = any(self._matching.values())
        last = len(batch) - 1
        kept = range(len(batch)) if wanted else (last,)
        items = [_Step(batch.step_scores(k), now, states[k].forecast) for k in kept]
        with self._cond:
            self._latest = items[-1]
            if wanted:
                for item in items:
                    if len(self._steps) >= self.queue_steps:
                        self._steps.popleft()
                        self.dropped_steps += 1
                    self._steps.append(item)
            self._messages.extend(messages)
            if wanted or messages:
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
            **self.status_extra,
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
        # One decision per step, not per topic: a subscriber gets a step's tables
        # together or not at all (a viewer joining agents and pairs needs both).
        within_budget = self._within_budget()
        for topic in TABLE_TOPICS:
            if topic == "forecast" and step.forecast is None:
                continue
            if not self._matching.get(topic, True):
                self.skipped[topic] += 1
                continue
            if not within_budget:
                self.over_budget[topic] += 1
                continue
            t0 = wallclock.thread_time()
            payload = self._encode(topic, step.scores, step.forecast)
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

    def _encode(self, table: str, scores: PairScores, forecast=None) -> bytes:
        frame = scores.frame
        if table == "pairs":
            arrow = pairs_arrow(scores, self.schemas["pairs"])
        elif table == "agents":
            arrow = agents_arrow(scores, self.schemas["agents"])
        else:
            arrow = forecast_arrow(scores, forecast)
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
            self._release(join=False)  # joined above, or close failed before it: not again
            if self.stats_dir is not None:  # the sink's own figures, one JSON file per run
                with contextlib.suppress(OSError):
                    self.stats_dir.mkdir(parents=True, exist_ok=True)
                    (self.stats_dir / f"{self.run_id}.json").write_text(json.dumps(self.stats()))

    def _release(self, join: bool) -> None:
        """Tell the publisher thread to stop (waiting for it with ``join``), and undeclare
        what was declared."""
        if self._thread is not None and self._thread.is_alive():
            with self._cond:
                self._stop = True
                self._cond.notify()
            if join:
                self._thread.join(timeout=10.0)
        for entity in (self._queryable, *self._listeners, *self._publishers.values()):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        # The token goes last: when it disappears, everything has been sent.
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()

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
    """A sink factory for :func:`bridge.sim.run.execute_run`; ``created`` collects the sinks."""

    def factory(context: RunContext) -> ZenohSink:
        sink = ZenohSink(
            bus.session,
            context.run_id,
            scenario=context.spec.scenario,
            alerts=options.alerts,
            queue_steps=options.queue_steps,
            status_period_s=options.status_period_s,
            budget=options.budget,
            stats_dir=options.stats_dir,
        )
        if created is not None:
            created.append(sink)
        return sink

    return factory
