"""Arrow tables for one step: the schema shared by the Parquet dataset and Zenoh.

Columns (``scenario`` and ``run`` are hive partition keys, not columns):

- ``agents``: step, time, agent_id, kind (name), the Frame's kinematic
  columns, lane, lane_pos, speed_limit, and ``field_total``, the ego's sum of
  the field over its pairs (eq. 11).
- ``pairs``: step, time, ego_id, other_id, ego_kind, other_kind and one
  float64 column per registered measure column (``field``, ``energy``,
  ``alpha_lon``, ``alpha_lat``, ``distance``, ``theta``, ...), in registry order.
- ``collisions``: SUMO's collisions, on the step each one starts.

Ids, kinds and lanes are dictionary-encoded strings: few distinct values,
many rows.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from risknet.frame import KIND_LABELS, PairScores

_DICT = pa.dictionary(pa.int32(), pa.string())
_KIND_DICTIONARY = pa.array(KIND_LABELS, type=pa.string())

AGENT_FLOAT_COLUMNS = (
    "x", "y", "vx", "vy", "heading", "speed", "accel", "length", "width", "mass",
)  # fmt: skip

AGENTS_SCHEMA = pa.schema(
    [
        ("step", pa.int32()),
        ("time", pa.float64()),
        ("agent_id", _DICT),
        ("kind", _DICT),
        *[(name, pa.float64()) for name in AGENT_FLOAT_COLUMNS],
        ("lane", _DICT),
        ("lane_pos", pa.float64()),
        ("speed_limit", pa.float64()),
        ("field_total", pa.float64()),
    ]
)

COLLISIONS_SCHEMA = pa.schema(
    [
        ("step", pa.int32()),
        ("time", pa.float64()),
        ("collider", pa.string()),
        ("victim", pa.string()),
        ("collider_type", pa.string()),
        ("victim_type", pa.string()),
        ("collider_speed", pa.float64()),
        ("victim_speed", pa.float64()),
        ("type", pa.string()),
        ("lane", pa.string()),
        ("pos", pa.float64()),
    ]
)


def pairs_schema(measure_columns: Iterable[str]) -> pa.Schema:
    return pa.schema(
        [
            ("step", pa.int32()),
            ("time", pa.float64()),
            ("ego_id", _DICT),
            ("other_id", _DICT),
            ("ego_kind", _DICT),
            ("other_kind", _DICT),
            *[(name, pa.float64()) for name in measure_columns],
        ]
    )


def _strings(values: np.ndarray) -> pa.Array:
    return pa.array(values.tolist(), type=pa.string())


def _dict_from_indices(indices: np.ndarray, dictionary: pa.Array) -> pa.DictionaryArray:
    return pa.DictionaryArray.from_arrays(pa.array(indices, type=pa.int32()), dictionary)


def _encode(values: np.ndarray) -> pa.DictionaryArray:
    return pa.array(values.tolist(), type=pa.string()).dictionary_encode()


def agents_table(scores: PairScores) -> pa.Table:
    frame = scores.frame
    n = frame.n
    columns = {
        "step": pa.array(np.full(n, frame.step, dtype=np.int32)),
        "time": pa.array(np.full(n, frame.time, dtype=np.float64)),
        "agent_id": _dict_from_indices(np.arange(n, dtype=np.int32), _strings(frame.agent_id)),
        "kind": _dict_from_indices(frame.kind.astype(np.int32), _KIND_DICTIONARY),
    }
    for name in AGENT_FLOAT_COLUMNS:
        columns[name] = pa.array(getattr(frame, name))
    columns["lane"] = _encode(frame.lane)
    columns["lane_pos"] = pa.array(frame.lane_pos)
    columns["speed_limit"] = pa.array(frame.speed_limit)
    columns["field_total"] = pa.array(scores.ego_totals("field"))
    return pa.Table.from_pydict(columns, schema=AGENTS_SCHEMA)


def pairs_table(scores: PairScores) -> pa.Table:
    frame, pairs = scores.frame, scores.pairs
    p = pairs.size
    ids = _strings(frame.agent_id)
    kind = frame.kind.astype(np.int32)
    columns = {
        "step": pa.array(np.full(p, frame.step, dtype=np.int32)),
        "time": pa.array(np.full(p, frame.time, dtype=np.float64)),
        "ego_id": _dict_from_indices(pairs.i, ids),
        "other_id": _dict_from_indices(pairs.j, ids),
        "ego_kind": _dict_from_indices(kind[pairs.i], _KIND_DICTIONARY),
        "other_kind": _dict_from_indices(kind[pairs.j], _KIND_DICTIONARY),
    }
    for name, values in scores.measures.items():
        columns[name] = pa.array(values, type=pa.float64())
    return pa.Table.from_pydict(columns, schema=pairs_schema(scores.measures))


def collisions_table(collisions) -> pa.Table:
    names = COLLISIONS_SCHEMA.names
    return pa.Table.from_pylist(
        [{k: getattr(c, k) for k in names} for c in collisions], schema=COLLISIONS_SCHEMA
    )
