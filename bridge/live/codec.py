"""Steps as Arrow tables for the live topics, and the Arrow IPC stream codec."""

from __future__ import annotations

import struct
from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from bridge.store.tables import (
    AGENTS_SCHEMA,
    FORECASTS_SCHEMA,
    KIND_DICTIONARY,
    agents_columns,
    build_table,
    coded_pairs_columns,
    forecast_rows,
)
from risknet.frame import PairScores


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
    """The step's pairs as an Arrow table of ``schema`` (the Parquet schema), equal to
    ``build_table([pairs_columns(scores)], schema)``, built as the Parquet sink builds
    it: ids and kinds as integer codes into dictionaries, no per-pair strings."""
    # A frame's ids are unique: the codes are its row numbers, the dictionary its ids.
    ids = pa.array(scores.frame.agent_id, type=pa.string())
    columns = coded_pairs_columns(scores)
    dictionaries = {"ego_id": ids, "other_id": ids}
    dictionaries.update(ego_kind=KIND_DICTIONARY, other_kind=KIND_DICTIONARY)
    return build_table([columns], schema, dictionaries)


def agents_arrow(scores: PairScores, schema: pa.Schema = AGENTS_SCHEMA) -> pa.Table:
    """The step's agents as an Arrow table of ``schema`` (the Parquet schema), equal to
    ``build_table([agents_columns(scores)], schema)``: ids and kinds as codes, lanes
    and leaders dictionary-encoded by Arrow."""
    frame = scores.frame
    ids = pa.array(frame.agent_id, type=pa.string())
    columns = agents_columns(scores, strings=False)
    columns.update(agent_id=np.arange(frame.n, dtype=np.int32), kind=frame.kind.astype(np.int32))
    columns.update(lane=frame.lane, leader_id=frame.leader_id)
    return build_table([columns], schema, {"agent_id": ids, "kind": KIND_DICTIONARY})


def forecast_arrow(scores: PairScores, forecast) -> pa.Table:
    """A step's forecast (``risknet.probabilistic.ModeForecast``) for the ``forecast``
    topic: the ``forecasts`` table's rows (agent x mode x horizon step) and each
    agent's R_i (``risk_forecast``, eq. 30) on its rows."""
    columns = forecast_rows(scores.frame, forecast)
    per_agent = scores.ego_totals("risk_forecast")[forecast.index]
    columns["risk_forecast"] = np.repeat(per_agent, forecast.modes * forecast.steps)
    schema = FORECASTS_SCHEMA.append(pa.field("risk_forecast", pa.float64()))
    return build_table([columns], schema)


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


class IpcStreamError(ValueError):
    """An Arrow IPC payload from outside (a scoring query, a controller's commands)
    refused before it is decoded; one line."""


def refuse_compressed(payload: bytes | memoryview) -> None:
    """Refuse compressed record batches before Arrow decodes them: a compressed buffer
    states its own decompressed size, which Arrow would allocate whatever the payload's
    size (a 16 MiB query could ask for gigabytes)."""
    try:
        messages = pa.ipc.MessageReader.open_stream(pa.py_buffer(payload))
        for message in messages:
            if message.type != "schema" and _is_compressed(message.metadata.to_pybytes()):
                raise IpcStreamError(
                    "compressed Arrow IPC batches are not accepted; send them uncompressed"
                )
    except (pa.ArrowInvalid, OSError) as exc:
        raise IpcStreamError(f"not an Arrow IPC stream ({short_reason(exc)})") from None


def short_reason(exc: BaseException) -> str:
    """Arrow's error, on one line and short enough to quote in a reply."""
    return " ".join(str(exc).split())[:200]


def _table(meta: bytes, pos: int) -> tuple[int, tuple[int, ...]]:
    """A flatbuffer table at ``pos``: its position and its vtable's field offsets."""
    vtable = pos - struct.unpack_from("<i", meta, pos)[0]
    size = struct.unpack_from("<H", meta, vtable)[0]
    return pos, struct.unpack_from(f"<{(size - 4) // 2}H", meta, vtable + 4)


def _child(meta: bytes, table: tuple[int, tuple[int, ...]], field: int):
    pos, offsets = table
    at = pos + offsets[field]
    return _table(meta, at + struct.unpack_from("<I", meta, at)[0])


def _is_compressed(meta: bytes) -> bool:
    """Whether an IPC message's metadata (Arrow's Message flatbuffer, format/Message.fbs)
    declares a body compression: Message.header (field 2) is a RecordBatch, or a
    DictionaryBatch (header type 2) whose data (field 1) is one; RecordBatch field 3
    is its compression."""
    try:
        message = _table(meta, struct.unpack_from("<I", meta, 0)[0])
        header_type = meta[message[0] + message[1][1]]
        batch = _child(meta, message, 2)
        if header_type == 2:
            batch = _child(meta, batch, 1)
        return len(batch[1]) > 3 and batch[1][3] != 0
    except (struct.error, IndexError):
        raise IpcStreamError("not an Arrow IPC stream (malformed message metadata)") from None
