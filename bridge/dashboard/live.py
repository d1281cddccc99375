"""The dashboard's Zenoh side: every run publishing under ``risknet/``, as it goes.

Every run's liveliness, status and alerts are followed; the tables (agents,
pairs) only of the runs that some page watches (:meth:`LiveWatcher.watch`).
Zenoh's threads only copy a sample's bytes into a small per-run buffer and
return (nothing is decoded there): the newest few steps of each table, the
status, the alerts and the liveliness. A step becomes *complete* when both
its ``agents`` and its ``pairs`` tables are in (a run's sink publishes a
step's tables together or not at all); the server takes complete steps from
:meth:`LiveWatcher.complete_since` and decodes them on its own thread. What
nobody takes in time is overwritten, so a slow page costs neither Zenoh nor
the run anything.
"""

from __future__ import annotations

import collections
import json
import threading
import time as wallclock
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from bridge.live.bus import check_endpoints, one_line, zenoh_config
from bridge.live.network import query_network
from bridge.live.options import ZenohConfigError, default_endpoint
from bridge.live.subscriber import parse_key

#: steps of each table kept while waiting for the step's other table
PENDING_STEPS = 8
#: complete steps kept for the server to take (it normally takes each at once)
COMPLETE_STEPS = 32
TABLES = ("agents", "pairs")


class BadRunId(ValueError):
    """A run id that cannot be one chunk of a Zenoh key (user input)."""


def check_run_key(run_id: str) -> str:
    """``run_id`` if it can name one run in ``risknet/<run_id>/...``, else :class:`BadRunId`.

    Refused: what Zenoh refuses as a key (an empty chunk, ``#``, ``?``, a lone ``$``)
    and also what it would take as a wildcard (``*``, ``**``, ``$*``): the page names
    one run, and a wildcard would ask, or subscribe to the tables of, every run."""
    import zenoh

    problem = not run_id or any(c in run_id for c in "/*$")
    if not problem:
        try:
            zenoh.KeyExpr(f"risknet/{run_id}/network")
        except Exception:  # zenoh.ZError: the reason is Zenoh's, with Rust source paths
            problem = True
    if problem:
        raise BadRunId(
            f"bad run id {run_id!r}: a run id is one non-empty part of a Zenoh key, "
            "without '/', '*', '$', '#' or '?'"
        )
    return run_id


def _finite_or_none(_constant: str) -> None:
    """``NaN``/``Infinity`` in a message (Python's json writes them, a run's sink too)
    read as null: the server writes strict JSON to the page (the browser's JSON has
    neither), so one NaN would make every message that carries it unsendable."""
    return None


@dataclass
class CompleteStep:
    seq: int  # counts the run's complete steps, from 1
    step: int
    time: float
    agents: bytes
    pairs: bytes
    received_at: float


@dataclass
class RunFeed:
    run_id: str
    alive: bool | None = None
    status: dict | None = None
    pending: dict[int, dict[str, bytes]] = field(default_factory=dict)
    complete: collections.deque = field(
        default_factory=lambda: collections.deque(maxlen=COMPLETE_STEPS)
    )
    completed: int = 0
    alerts: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    alerts_seen: int = 0
    first_seen: float = field(default_factory=wallclock.time)

    def summary(self) -> dict:
        s = self.status or {}
        return {
            "run_id": self.run_id,
            "scenario": s.get("scenario", ""),
            "alive": self.alive,
            "status": s.get("status", "running" if self.alive else "unknown"),
            "final": bool(s.get("final")),
            "step": s.get("step"),
            "time": s.get("time"),
            "agents": s.get("agents"),
            "pairs": s.get("pairs"),
            "steps_received": self.completed,
        }


class LiveWatcher:
    """Follows the runs on Zenoh (module docstring); ``notify()`` is called, from Zenoh's
    threads, whenever something arrived (it must return at once)."""

    def __init__(
        self,
        *,
        connect: Sequence[str] | None = None,
        listen: Sequence[str] = (),
        config_file: str | Path | None = None,
        notify: Callable[[], None] = lambda: None,
    ) -> None:
        import zenoh

        if connect is None:
            connect = () if (listen or config_file) else (default_endpoint(),)
        check_endpoints("--connect", connect)
        check_endpoints("--listen", listen)
        self.connect, self.listen = list(connect), list(listen)
        self.config_file = None if config_file is None else str(config_file)
        try:
            self.session = zenoh.open(
                zenoh_config(connect=connect, listen=listen, config_file=config_file)
            )
        except ZenohConfigError:
            raise
        except Exception as exc:
            raise ZenohConfigError(f"zenoh: cannot open a session ({one_line(exc)})") from None
        self.notify = notify
        self._lock = threading.Lock()
        self._runs: dict[str, RunFeed] = {}
        self.received = collections.Counter()
        self.ignored = collections.Counter()  # status/alerts messages that are not a JSON object
        # The tables only of the runs a page watches: a run nobody looks at has no
        # subscriber to its tables, so it encodes and sends none (its sink checks).
        self._networks: dict[str, dict | None] = {}  # None: being fetched
        self._watchers: collections.Counter = collections.Counter()
        self._table_subscribers: dict[str, list] = {}
        self._entities = [self.session.declare_subscriber("risknet/*/status", self._on_json)]
        self._entities.append(self.session.declare_subscriber("risknet/*/alerts", self._on_json))
        self._entities.append(
            self.session.liveliness().declare_subscriber(
                "risknet/*/alive", self._on_alive, history=True
            )
        )

    # -- Zenoh's threads: copy, store, return ---------------------------------------
    def _feed(self, run_id: str) -> RunFeed:
        feed = self._runs.get(run_id)
        if feed is None:
            feed = self._runs[run_id] = RunFeed(run_id)
        return feed

    def _on_table(self, sample) -> None:
        run_id, topic = parse_key(str(sample.key_expr))
        try:
            attachment = json.loads(sample.attachment.to_bytes())
            step, sim_time = int(attachment["step"]), float(attachment["time"])
        except Exception:  # not a risknet table message
            return
        payload = sample.payload.to_bytes()
        with self._lock:
            self.received[topic] += 1
            feed = self._feed(run_id)
            tables = feed.pending.setdefault(step, {})
            tables[topic] = payload
            if all(t in tables for t in TABLES):
                del feed.pending[step]
                feed.completed += 1
                feed.complete.append(
                    CompleteStep(feed.completed, step, sim_time, tables["agents"],
                                 tables["pairs"], wallclock.time())
                )  # fmt: skip
            while len(feed.pending) > PENDING_STEPS:
                del feed.pending[min(feed.pending)]
        self.notify()

    def _on_json(self, sample) -> None:
        run_id, topic = parse_key(str(sample.key_expr))
        try:
            data = json.loads(sample.payload.to_bytes(), parse_constant=_finite_or_none)
        except ValueError:  # not JSON (or not UTF-8)
            data = None
        with self._lock:
            self.received[topic] += 1
            if not isinstance(data, dict):
                # Anyone on Zenoh may publish here; the run list and the pages read the
                # fields of an object, so anything else ([1], "x", null) is dropped, counted.
                self.ignored[topic] += 1
                return
            feed = self._feed(run_id)
            if topic == "status":
                feed.status = data
                if feed.alive is None:
                    feed.alive = not data.get("final")
            else:
                feed.alerts_seen += 1
                feed.alerts.append((feed.alerts_seen, data))
        self.notify()

    def _on_alive(self, sample) -> None:
        import zenoh

        run_id, _ = parse_key(str(sample.key_expr))
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self._feed(run_id).alive = alive
            fetch = alive and run_id not in self._networks
            if fetch:
                self._networks[run_id] = None  # asked for
        if fetch:
            # Ask for the road while the run is alive (a short run may be gone before a
            # page asks), on a thread of its own: a query must not wait on Zenoh's thread.
            threading.Thread(target=self._fetch_network, args=(run_id,), daemon=True).start()
        self.notify()

    def _fetch_network(self, run_id: str) -> None:
        try:
            shapes = _shapes(run_id, query_network(self.session, run_id, timeout=5.0))
        except Exception:
            with self._lock:
                self._networks.pop(run_id, None)  # a page's request asks again
            return
        with self._lock:
            self._networks[run_id] = shapes

    # -- the server's thread ---------------------------------------------------------
    def watch(self, run_id: str) -> None:
        """A page watches ``run_id``: subscribe to its tables (once for all pages).

        A run id that is not one key chunk (:func:`check_run_key`) names no run: nothing
        is subscribed (a ``*`` would make every run encode and send its tables)."""
        self._watchers[run_id] += 1
        if self._watchers[run_id] == 1:
            try:
                check_run_key(run_id)
                self._table_subscribers[run_id] = [
                    self.session.declare_subscriber(f"risknet/{run_id}/{t}", self._on_table)
                    for t in TABLES
                ]
            except Exception:  # BadRunId, or Zenoh refused the key: no such run
                self._table_subscribers[run_id] = []

    def unwatch(self, run_id: str) -> None:
        """A page stopped watching ``run_id``; the last one unsubscribes from its tables."""
        self._watchers[run_id] -= 1
        if self._watchers[run_id] <= 0:
            del self._watchers[run_id]
            for subscriber in self._table_subscribers.pop(run_id, []):
                try:
                    subscriber.undeclare()
                except Exception:
                    pass

    def runs(self) -> list[dict]:
        with self._lock:
            return [self._runs[r].summary() for r in sorted(self._runs)]

    def steps_received(self, run_id: str) -> int:
        """Complete steps (both tables) received from the run so far."""
        with self._lock:
            feed = self._runs.get(run_id)
            return 0 if feed is None else feed.completed

    def knows(self, run_id: str) -> bool:
        with self._lock:
            return run_id in self._runs

    def complete_since(self, run_id: str, seq: int) -> list[CompleteStep]:
        """The run's complete steps after ``seq`` that are still held, oldest first."""
        with self._lock:
            feed = self._runs.get(run_id)
            if feed is None:
                return []
            return [c for c in feed.complete if c.seq > seq]

    def alerts_since(self, run_id: str, seq: int) -> tuple[list[dict], int]:
        with self._lock:
            feed = self._runs.get(run_id)
            if feed is None:
                return [], seq
            return [a for n, a in feed.alerts if n > seq], feed.alerts_seen

    def connection(self) -> dict:
        """Whether any Zenoh peer or router is reached, and a sentence for the page."""
        info = self.session.info
        reached = bool(list(info.routers_zid()) or list(info.peers_zid()))
        where = [*self.connect, *(f"listening on {ep}" for ep in self.listen)]
        where_text = ", ".join(where) or f"config {self.config_file}"
        if reached:
            message = f"zenoh: connected ({where_text})"
        elif self.connect:
            message = (
                f"zenoh: cannot reach {', '.join(self.connect)}; is a run or router there? "
                "(retrying)"
            )
        elif self._runs:
            message = f"zenoh: {where_text}; no run is connected now"
        else:
            message = f"zenoh: {where_text}; no run has connected yet"
        return {"reached": reached, "endpoints": where, "message": message}

    def network(self, run_id: str, timeout: float = 3.0) -> dict:
        """The run's lane and junction shapes, fetched when its token appeared or asked
        now (blocking: call it off the event loop). :class:`BadRunId` for a run id that
        is not one key chunk, LookupError when the run does not answer, ValueError when
        its answer is not a JSON object."""
        check_run_key(run_id)
        with self._lock:
            shapes = self._networks.get(run_id)
        if shapes is not None:
            return shapes
        try:
            reply = query_network(self.session, run_id, timeout)
        except ValueError:  # the reply is not JSON: said as one, below
            reply = None
        shapes = _shapes(run_id, reply)
        with self._lock:
            self._networks[run_id] = shapes
        return shapes

    def close(self) -> None:
        for run_id in list(self._watchers):
            self._watchers[run_id] = 1
            self.unwatch(run_id)
        for entity in self._entities:
            try:
                entity.undeclare()
            except Exception:
                pass
        try:
            self.session.close()
        except Exception:
            pass


def _shapes(run_id: str, reply) -> dict:
    """The reply to ``risknet/<run>/network`` if it is a JSON object (anyone on Zenoh can
    answer; the page reads fields of an object)."""
    if not isinstance(reply, dict):
        raise ValueError(f"run {run_id} answered its network query with no JSON object")
    return reply
