"""A scoring query's payload -> Frames, within bounds, with errors that name the column.

The payload is one Arrow IPC stream, one record batch per frame, oldest first, with
the columns of ``risknet.client.REQUIRED_COLUMNS`` and optionally those of
``OPTIONAL_COLUMNS`` (others are ignored, so a slice of a stored ``agents`` table can
be sent as it is). Bounds (:class:`QueryLimits`) are checked before the work they
guard: the payload's size before Arrow reads it, the frame count and each frame's
agents as the batches are read (reading a batch from the payload's buffer copies
nothing), so an oversized query costs its bytes and no more.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from bridge.live.codec import IpcStreamError, refuse_compressed, short_reason
from bridge.serve.limits import QueryLimits
from risknet.client import REQUIRED_COLUMNS
from risknet.frame import KIND_LABELS, Frame, mass_for_kinds

_FLOATS = ("x", "y", "vx", "vy", "heading", "length", "width")
_OPTIONAL_FLOATS = ("speed", "accel", "mass", "speed_limit", "lane_pos", "leader_gap")
_OPTIONAL_STRINGS = ("lane", "leader_id")


class QueryError(ValueError):
    """A query the service refuses; the message names the column or the limit."""


def read_batches(payload: bytes | memoryview, limits: QueryLimits) -> list[pa.RecordBatch]:
    """The payload's record batches (one per frame), checked against ``limits``."""
    size = len(payload)
    if size == 0:
        raise QueryError("empty query: expected an Arrow IPC stream with one batch per frame")
    if size > limits.max_bytes:
        raise QueryError(f"payload of {size} bytes is over the limit of {limits.max_bytes}")
    try:
        refuse_compressed(payload)
    except IpcStreamError as exc:
        raise QueryError(str(exc)) from None
    try:
        reader = pa.ipc.open_stream(pa.py_buffer(payload))
    except (pa.ArrowInvalid, OSError) as exc:
        raise QueryError(f"not an Arrow IPC stream ({short_reason(exc)})") from None
    batches: list[pa.RecordBatch] = []
    while True:
        try:
            batch = reader.read_next_batch()
        except StopIteration:
            break
        except (pa.ArrowInvalid, OSError) as exc:
            raise QueryError(
                f"frame {len(batches)}: unreadable Arrow batch ({short_reason(exc)})"
            ) from None
        if len(batches) == limits.max_frames:
            raise QueryError(f"more than {limits.max_frames} frames in one query")
        if batch.num_rows > limits.max_agents:
            raise QueryError(
                f"frame {len(batches)} has {batch.num_rows} agents, over the limit of "
                f"{limits.max_agents}"
            )
        batches.append(batch)
    if not batches:
        raise QueryError("the Arrow stream holds no frame (no record batch)")
    return batches


def _strings(batch: pa.RecordBatch, name: str, *, required: bool) -> np.ndarray:
    array = batch.column(name)
    if pa.types.is_dictionary(array.type):
        array = array.dictionary_decode()
    if not (pa.types.is_string(array.type) or pa.types.is_large_string(array.type)):
        if not pa.types.is_integer(array.type):
            raise QueryError(f"column {name!r} must hold strings, got {array.type}")
        array = pc.cast(array, pa.string())
    if array.null_count:
        if required:
            raise QueryError(f"column {name!r} has {array.null_count} null value(s)")
        array = pc.fill_null(array, "")
    return np.asarray(array.to_numpy(zero_copy_only=False), dtype=object)


def _floats(batch: pa.RecordBatch, name: str, *, required: bool) -> np.ndarray:
    array = batch.column(name)
    if not (pa.types.is_floating(array.type) or pa.types.is_integer(array.type)):
        raise QueryError(f"column {name!r} must be numeric, got {array.type}")
    if array.null_count and required:
        raise QueryError(f"column {name!r} has {array.null_count} null value(s)")
    if array.type == pa.float64() and not array.null_count:  # what the client sends
        values = np.array(array.to_numpy(zero_copy_only=True), dtype=np.float64)  # writable
    else:
        values = pc.cast(array, pa.float64()).to_numpy(zero_copy_only=False)
        values = np.array(values, dtype=np.float64)  # writable, nulls are NaN
    if required and not np.isfinite(values).all():
        first = int(np.flatnonzero(~np.isfinite(values))[0])
        raise QueryError(f"column {name!r} is not finite in row {first}: {values[first]}")
    return values


def _kinds(batch: pa.RecordBatch) -> np.ndarray:
    array = batch.column("kind")
    if pa.types.is_dictionary(array.type):
        array = array.dictionary_decode()
    if array.null_count:
        raise QueryError(f"column 'kind' has {array.null_count} null value(s)")
    if pa.types.is_integer(array.type):
        codes = array.to_numpy(zero_copy_only=False).astype(np.int64)
        bad = (codes < 0) | (codes >= len(KIND_LABELS))
        if bad.any():
            raise QueryError(
                f"column 'kind': {int(codes[bad][0])} is not a kind code (0-{len(KIND_LABELS) - 1})"
            )
        return codes.astype(np.int8)
    if not (pa.types.is_string(array.type) or pa.types.is_large_string(array.type)):
        raise QueryError(f"column 'kind' must hold kind names or codes, got {array.type}")
    codes = pc.index_in(pc.utf8_lower(array), value_set=pa.array(KIND_LABELS))
    if codes.null_count:
        unknown = array.filter(pc.is_null(codes))[0].as_py()
        raise QueryError(
            f"column 'kind': unknown kind {unknown!r}; expected one of {', '.join(KIND_LABELS)}"
        )
    return codes.to_numpy(zero_copy_only=False).astype(np.int8)


def _scalar(batch: pa.RecordBatch, name: str, default: float) -> float:
    if name not in batch.schema.names or batch.num_rows == 0:
        return default
    values = _floats(batch, name, required=False)
    return float(values[0]) if np.isfinite(values[0]) else default


def batch_to_frame(batch: pa.RecordBatch, index: int = 0) -> Frame:
    """One record batch -> a validated Frame (QueryError naming the column otherwise)."""
    names = set(batch.schema.names)
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise QueryError(
            f"frame {index}: missing column(s) {', '.join(missing)}; "
            f"required: {', '.join(REQUIRED_COLUMNS)}"
        )
    try:
        columns = {name: _floats(batch, name, required=True) for name in _FLOATS}
        agent_id = _strings(batch, "agent_id", required=True)
        kind = _kinds(batch)
        for name in _OPTIONAL_FLOATS:
            if name in names:
                columns[name] = _floats(batch, name, required=False)
        for name in _OPTIONAL_STRINGS:
            if name in names:
                columns[name] = _strings(batch, name, required=False)
    except QueryError as exc:
        raise QueryError(f"frame {index}: {exc}") from None
    derived_speed = np.hypot(columns["vx"], columns["vy"])
    if "speed" not in columns:
        columns["speed"] = derived_speed
    else:  # a null speed is derived too (docs/zenoh.md), row by row
        columns["speed"] = np.where(np.isnan(columns["speed"]), derived_speed, columns["speed"])
    if "accel" in columns:
        columns["accel"] = np.nan_to_num(columns["accel"], nan=0.0)
    if "mass" in columns and np.isnan(columns["mass"]).any():  # a missing mass: the kind's
        columns["mass"] = np.where(np.isnan(columns["mass"]), mass_for_kinds(kind), columns["mass"])
    step = _scalar(batch, "step", index)
    if not (step == int(step) and 0 <= step < 2**31):  # the pairs table's int32 step
        raise QueryError(f"frame {index}: step {step:g} is not a whole number from 0 to 2^31 - 1")
    frame = Frame.from_kinematics(
        step=int(step),
        time=_scalar(batch, "time", 0.0),
        agent_id=agent_id,
        kind=kind,
        **columns,
    )
    try:
        frame.validate()
    except ValueError as exc:
        text = str(exc).replace("Frame.", "column ")
        raise QueryError(f"frame {index}: {text}") from None
    return frame


def decode_query(payload: bytes | memoryview, limits: QueryLimits) -> list[Frame]:
    """Every frame of a query, oldest first."""
    return [batch_to_frame(b, k) for k, b in enumerate(read_batches(payload, limits))]
