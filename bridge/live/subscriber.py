"""Watch live risk: a Python API for your own code, and the ``risknet subscribe`` view.

Python::

    from bridge.live.subscriber import RiskSubscriber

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
import threading
import time as wallclock
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from bridge.live.bus import check_endpoints, one_line, zenoh_config
from bridge.live.codec import decode_ipc
from bridge.live.options import (
    ARROW_STREAM,
    DEFAULT_KEYEXPR,
    KEY_PREFIX,
    ZenohConfigError,
    default_endpoint,
    key,
)

_UNDECODABLE = object()  # LiveMessage.data() of a payload that is not JSON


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
        """The step's table (pairs or agents), with the Parquet columns. Raises ValueError
        (pyarrow's ArrowInvalid is one) when the payload is not one."""
        if not self.is_table:
            raise ValueError(f"{self.key} carries {self.encoding or 'no encoding'}, not a table")
        if self._table is None:
            self._table = decode_ipc(self.payload)
        return self._table

    def to_pandas(self):
        return self.table().to_pandas()

    def data(self):
        """The JSON body of alerts and status messages (and ``{"alive": ...}`` events);
        None when there is none, or when the payload is not JSON: anyone may put on a
        run's keys (its control key takes commands from anyone), so a subscriber of
        ``risknet/**`` sees whatever was put there (:attr:`undecodable` says so)."""
        if self._data is None and self.payload:
            try:
                self._data = json.loads(self.payload)
            except ValueError:  # not UTF-8, or not JSON
                self._data = _UNDECODABLE
        return None if self._data is _UNDECODABLE else self._data

    @property
    def undecodable(self) -> bool:
        """Whether the payload is neither the table nor the JSON its encoding says."""
        if self.is_table:
            try:
                self.table()
            except ValueError:
                return True
            return False
        self.data()
        return self._data is _UNDECODABLE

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


def _open_session(connect, listen, config_file):
    """The subscriber's session: a client when it only connects, else a peer."""
    import zenoh

    if connect and not listen and config_file is None:
        # A router forwards to and from clients but never between two peers it
        # serves (zenoh 1.10: peers are expected to mesh, and runs that only connect
        # do not listen), so a peer subscriber on a router would hear no run
        # (tests/bridge/serve/test_router.py). A client needs its endpoint up when it
        # opens; when it is not, a peer keeps retrying in the background as before.
        try:
            return zenoh.open(zenoh_config(connect=connect, mode="client"))
        except Exception:  # zenoh's own error type: nobody there yet
            pass
    cfg = zenoh_config(connect=connect, listen=listen, config_file=config_file)
    if connect and config_file is None:
        # Nobody there yet: a subscriber started before its run. Zenoh retries after
        # 1 s, then 2 s, 4 s, 4 s...: a run of a few seconds fell between two tries and
        # was missed whole. Every quarter second costs a refused loopback connect.
        cfg.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    return zenoh.open(cfg)


#: how often a subscriber that found no one at its endpoints tries again
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 250, "period_increase_factor": 1.0}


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
                session = _open_session(connect, listen, config_file)
            except ZenohConfigError:
                raise
            except Exception as exc:
                raise ZenohConfigError(f"zenoh: cannot open a session ({one_line(exc)})") from None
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
    @property
    def pending(self) -> int:
        """Messages received and not yet taken with :meth:`recv`."""
        return len(self._pending)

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


def higher_is_riskier(table: pa.Table, column: str) -> bool:
    """True if a larger value of ``column`` is riskier (from the run's schema metadata)."""
    meta = (table.schema.metadata or {}).get(b"risknet.columns")
    if meta:
        info = json.loads(meta).get(column)
        if info is not None and info.get("higher_is_riskier") is not None:
            return bool(info["higher_is_riskier"])
    return True


def risk_columns(table: pa.Table) -> list[str]:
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
    key_values = -values if higher_is_riskier(table, column) else values
    key_values = np.where(np.isnan(key_values), np.inf, key_values)
    if n is not None and n < len(key_values):
        idx = np.argpartition(key_values, n - 1)[:n]
        idx = idx[np.argsort(key_values[idx], kind="stable")]
    else:
        idx = np.argsort(key_values, kind="stable")
    return table.take(pa.array(idx))
