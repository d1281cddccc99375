"""``risknet/score``: a Zenoh queryable that scores the frame a query carries.

Each query is one Arrow IPC stream of frames (``bridge.serve.frames``); the reply is
the latest frame's pairs as the Parquet ``pairs`` table (same columns, same types,
built by the same code as the live ``pairs`` topic), or an error reply with one JSON
object ``{"error": "..."}`` naming the bad column or the exceeded limit.

Zenoh hands queries over on its own threads, which must not be held by scoring
(docs/zenoh.md), so the callback only queues the query; one worker thread decodes,
scores and replies. A full queue is answered at once with a "busy" error rather
than queued without bound. No query can stop the service: every failure of one
query becomes its error reply.
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
import time as wallclock
from collections import Counter
from dataclasses import dataclass, field

import pyarrow as pa

from bridge.live.codec import column_metadata, encode_ipc, pairs_arrow
from bridge.serve.frames import QueryError, decode_query
from bridge.serve.limits import QueryLimits
from bridge.store.tables import pairs_schema
from risknet.client import ARROW_STREAM, SCORE_KEY
from risknet.config import EngineConfig
from risknet.engine import score_frame
from risknet.measures import COLUMNS, FORECAST_COLUMNS

#: queries waiting for the worker; beyond this a query is answered "busy"
QUEUE_DEPTH = 64


@dataclass
class ServiceStats:
    answered: int = 0
    refused: Counter = field(default_factory=Counter)  # error replies, by reason
    busy_s: float = 0.0  # [s] worker time spent decoding, scoring, encoding


class ScoreService:
    """Answers ``key`` (default ``risknet/score``) on ``session`` until :meth:`close`."""

    def __init__(
        self,
        session,
        config: EngineConfig | None = None,
        limits: QueryLimits | None = None,
        key: str = SCORE_KEY,
        forecaster=None,
    ) -> None:
        import zenoh

        self.session, self.key = session, key
        self.config = config or EngineConfig()
        self.limits = limits or QueryLimits()
        self.stats = ServiceStats()
        # a bridge.sim.forecast.Forecaster: risk_forecast from the query's frames
        self.forecaster = forecaster
        self.schema = pairs_schema(list(COLUMNS))
        self._metadata = {
            "risknet.table": "pairs",
            "risknet.columns": json.dumps(column_metadata(self.schema.names)),
        }
        self._arrow = zenoh.Encoding(ARROW_STREAM)
        self._queue: queue.Queue = queue.Queue(QUEUE_DEPTH)
        self._worker = threading.Thread(target=self._work, name="risknet-serve", daemon=True)
        self._worker.start()
        self._queryable = session.declare_queryable(key, self._on_query, complete=True)

    def _on_query(self, query) -> None:  # on a Zenoh thread: hand over, never work here
        try:
            self._queue.put_nowait(query)
        except queue.Full:
            with query:
                self._refuse(query, "busy: too many queries waiting, try again", "busy")

    def _refuse(self, query, message: str, reason: str) -> None:
        self.stats.refused[reason] += 1
        with contextlib.suppress(Exception):
            query.reply_err(json.dumps({"error": message}))

    def _work(self) -> None:
        while True:
            query = self._queue.get()
            if query is None:
                return
            t0 = wallclock.perf_counter()
            # Leaving the block finalizes the query: the client stops waiting.
            with query:
                self._answer(query)
            self.stats.busy_s += wallclock.perf_counter() - t0

    def _answer(self, query) -> None:
        payload = query.payload
        try:
            if payload is None:
                raise QueryError(
                    "empty query: expected an Arrow IPC stream with one batch per frame"
                )
            frames = decode_query(payload.to_bytes(), self.limits)
            table = self.score(frames)
            frame = frames[-1]
            metadata = {**self._metadata, "risknet.step": str(frame.step),
                        "risknet.time": f"{frame.time!r}"}  # fmt: skip
            body = encode_ipc(table, metadata)
        except QueryError as exc:
            self._refuse(query, str(exc), "bad query")
            return
        except Exception as exc:  # a defect, not the client's fault: say so, keep serving
            # (the encoding too: raised here it would end the service's only worker)
            self._refuse(query, f"internal error: {type(exc).__name__}: {exc}", "internal")
            return
        with contextlib.suppress(Exception):
            query.reply(self.key, body, encoding=self._arrow)
            self.stats.answered += 1

    def score(self, frames) -> pa.Table:
        """The latest frame's pairs as the Parquet ``pairs`` table."""
        scores = score_frame(frames[-1], self.config)
        if self.forecaster is not None:
            from risknet.probabilistic import forecast_risk

            forecast = self.forecaster(frames)  # oldest first, as a run's 0.2 s history
            engine = self.config
            risk = forecast_risk(frames[-1], scores.pairs, forecast, engine.field, engine.forecast)
            for column in FORECAST_COLUMNS:
                scores.measures[column.name] = risk[column.name]
        return pairs_arrow(scores, self.schema)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._queryable.undeclare()
        self._queue.put(None)
        self._worker.join(timeout=10)
