"""Score frames with a remote ``risknet serve`` over Zenoh: ``score(frames, connect=...)``.

The client of the scoring service (``risknet/score``, docs/zenoh.md): it sends one
query carrying the frames as an Arrow IPC stream (one record batch per frame, oldest
first, the agents table's columns) and returns the reply, the pairs table of the
latest frame with the Parquet ``pairs`` columns and types.

It lives in the core package so that ``import risknet`` is all a user of another
simulator needs, yet the core's rule holds: nothing here imports ``bridge``, and
``zenoh`` and ``pyarrow`` are imported inside the functions, so importing ``risknet``
loads neither (tests/test_layering.py). The encoding below is the contract itself
(column names and types), small enough to keep here rather than share with
``bridge.serve``, whose decoder checks every column a client may send.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from risknet.frame import KIND_LABELS, Frame

#: the queryable's key (``risknet serve``)
SCORE_KEY = "risknet/score"
ARROW_STREAM = "application/vnd.apache.arrow.stream"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7449"  # risknet serve's default (runs use 7448)

#: columns a query's frame must carry, and those it may carry (docs/zenoh.md)
REQUIRED_COLUMNS = ("agent_id", "kind", "x", "y", "vx", "vy", "heading", "length", "width")
OPTIONAL_COLUMNS = (
    "step", "time", "speed", "accel", "mass", "speed_limit", "lane", "lane_pos",
    "leader_id", "leader_gap",
)  # fmt: skip


class ScoreError(RuntimeError):
    """The service answered with an error (its message names the bad column or limit),
    or no service answered."""


def frame_columns(frame: Frame) -> dict[str, np.ndarray]:
    """A :class:`Frame` as the query's columns (kinds as their names)."""
    names = np.array(KIND_LABELS, dtype=object)
    columns: dict[str, Any] = {
        "step": np.full(frame.n, frame.step, dtype=np.int32),
        "time": np.full(frame.n, frame.time, dtype=np.float64),
        "agent_id": frame.agent_id,
        "kind": names[frame.kind.astype(np.int64)],
    }
    for name in REQUIRED_COLUMNS[2:] + OPTIONAL_COLUMNS[2:]:
        if name not in columns:
            columns[name] = getattr(frame, name)
    return columns


def _batch(frame):
    """One frame (a Frame, a pyarrow Table or RecordBatch, a pandas DataFrame or a dict
    of columns) as one Arrow record batch."""
    import pyarrow as pa

    if isinstance(frame, Frame):
        frame = frame_columns(frame)
    if isinstance(frame, dict):
        arrays = {}
        for name, values in frame.items():
            values = np.asarray(values)
            arrays[name] = pa.array(values.astype(str) if values.dtype.kind == "U" else values)
        return pa.RecordBatch.from_pydict(arrays)
    if isinstance(frame, pa.RecordBatch):
        return frame
    if not isinstance(frame, pa.Table):  # pandas and anything else Arrow understands
        frame = pa.Table.from_pandas(frame, preserve_index=False)
    batches = frame.combine_chunks().to_batches()
    if not batches:
        return pa.RecordBatch.from_pylist([], schema=frame.schema)
    return batches[0]


def encode_frames(frames) -> bytes:
    """The query payload: one Arrow IPC stream, one record batch per frame, oldest first.

    ``frames`` is one frame or a list of frames (see :func:`_batch` for the forms);
    every frame must have the same columns and types.
    """
    import pyarrow as pa

    if not isinstance(frames, list | tuple):
        frames = [frames]
    batches = [_batch(f) for f in frames]
    if not batches:
        raise ValueError("no frame to score")
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batches[0].schema) as writer:
        for batch in batches:
            if batch.schema != batches[0].schema:
                batch = batch.cast(batches[0].schema)  # same columns, types unified
            writer.write_batch(batch)
    return sink.getvalue().to_pybytes()


def _config(connect: Sequence[str]):
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("client"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return cfg


class ScoreClient:
    """One Zenoh session to a scoring service, for many queries (``with`` closes it)."""

    def __init__(
        self, connect: str | Sequence[str] = DEFAULT_ENDPOINT, *, config=None, session=None
    ) -> None:
        import zenoh

        connect = [connect] if isinstance(connect, str) else list(connect)
        self._own = session is None
        if session is None:
            try:
                session = zenoh.open(config or _config(connect))
            except Exception as exc:  # zenoh's own error type
                where = ", ".join(connect)
                raise ScoreError(f"cannot reach a scoring service at {where} ({exc})") from None
        self.session = session
        self._encoding = zenoh.Encoding(ARROW_STREAM)

    def score(self, frames, timeout: float = 10.0):
        """The pairs of the latest of ``frames`` (a pyarrow Table); ScoreError when the
        service refuses the query or none answers within ``timeout`` seconds."""
        import pyarrow as pa

        payload = encode_frames(frames)
        replies = self.session.get(
            SCORE_KEY, payload=payload, encoding=self._encoding, timeout=timeout
        )
        for reply in replies:
            if reply.ok is not None:
                return pa.ipc.open_stream(pa.py_buffer(reply.ok.payload.to_bytes())).read_all()
            raise ScoreError(_error_text(reply.err.payload.to_bytes()))
        raise ScoreError(f"no scoring service answered on {SCORE_KEY} within {timeout:g} s")

    def close(self) -> None:
        if self._own:
            self.session.close()

    def __enter__(self) -> ScoreClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _error_text(payload: bytes) -> str:
    try:
        return str(json.loads(payload)["error"])
    except (ValueError, KeyError, TypeError):
        return payload.decode("utf-8", errors="replace")


def score(frames, connect: str | Sequence[str] = DEFAULT_ENDPOINT, timeout: float = 10.0):
    """Score ``frames`` (one frame or a list, oldest first) with the service at
    ``connect``; the latest frame's pairs as a pyarrow Table with the Parquet ``pairs``
    columns. Opens and closes a session: for many frames use :class:`ScoreClient`."""
    with ScoreClient(connect) as client:
        return client.score(frames, timeout=timeout)


__all__ = [
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "SCORE_KEY",
    "ScoreClient",
    "ScoreError",
    "encode_frames",
    "frame_columns",
    "score",
]
