"""``risknet/<run>/network``: the queryable a run answers with the road it drives on.

The reply is JSON (``application/json``): the lane and junction shapes of the
SUMO net the run loaded (``bridge.sim.network.net_shapes``) plus ``run_id``.
It is built once when the run starts, so answering a query is one copy of
bytes, done on Zenoh's thread; the queryable lives as long as the run.
"""

from __future__ import annotations

import contextlib
import json
from typing import TYPE_CHECKING

from bridge.live.options import JSON, key

if TYPE_CHECKING:
    from collections.abc import Sequence

    import zenoh

    from bridge.sim.session import StepState
    from risknet.frame import PairScores, ScoredSteps

NETWORK_TOPIC = "network"


class NetworkQueryable:
    """Answers ``risknet/<run_id>/network`` with ``shapes`` for the life of the run.

    It has the sink interface (``write`` does nothing), so the run opens it with
    its other sinks and closes it when the run ends.
    """

    def __init__(self, session: zenoh.Session, run_id: str, shapes: dict) -> None:
        import zenoh

        self.run_id = run_id
        self.key = key(run_id, NETWORK_TOPIC)
        self.payload = json.dumps({"run_id": run_id, **shapes}, separators=(",", ":")).encode()
        self.queries = 0
        self._encoding = zenoh.Encoding(JSON)
        self._queryable = session.declare_queryable(self.key, self._on_query, complete=True)

    def _on_query(self, query) -> None:
        # The payload is ready: replying copies it and returns, Zenoh's thread is not held.
        self.queries += 1
        with query, contextlib.suppress(Exception):
            query.reply(self.key, self.payload, encoding=self._encoding)

    def write(self, state: StepState, scores: PairScores) -> None:
        pass

    def write_steps(self, states: Sequence[StepState], batch: ScoredSteps) -> None:
        # Nothing to do either; without it the run would cut each step's own scores out
        # of every batch for ``write`` (~20 us a step at the default intersection).
        pass

    def close(self, status: str = "completed") -> None:
        with contextlib.suppress(Exception):
            self._queryable.undeclare()


def query_network(session: zenoh.Session, run_id: str, timeout: float = 3.0) -> dict:
    """The lane and junction shapes of a run, asked over Zenoh (LookupError without reply)."""
    replies = session.get(key(run_id, NETWORK_TOPIC), timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise LookupError(f"run {run_id} did not answer {key(run_id, NETWORK_TOPIC)}")
