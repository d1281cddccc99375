"""Arrow tables for one step: the schema shared by the Parquet dataset and Zenoh.

Columns (``scenario`` and ``run`` are hive partition keys, not columns):

- ``agents``: step, time, agent_id, kind (name), the Frame's kinematic
  columns, lane, lane_pos, speed_limit, leader_id, leader_gap, and ``field_total``, the ego's sum of
  the field over its pairs (eq. 11).
- ``pairs``: step, time, ego_id, other_id, ego_kind, other_kind and one
  float32 column per registered measure column (``field``, ``energy``,
  ``alpha_lon``, ``alpha_lat``, ``distance``, ``ttc``, ...), in registry order,
  then the forecast columns (``risknet.measures.FORECAST_COLUMNS``:
  ``risk_forecast``, ``risk_forecast_closing``), null on steps without a forecast.
- ``agents`` also carries each forecast column as the ego's R_i of eq. (30), null
  on steps without a forecast, and ``controlled``: True where an external
  controller drives the agent (``bridge.control``).
- ``collisions``: SUMO's collisions, on the step each one starts.
- ``forecasts`` (runs with ``--store-forecasts``): every forecast's modes, one row
  per forecast time x agent x mode x horizon step.

Ids, kinds and lanes are dictionary-encoded strings: few distinct values,
many rows.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from risknet.frame import KIND_LABELS, PairScores
from risknet.measures import FORECAST_COLUMNS

_DICT = pa.dictionary(pa.int32(), pa.string())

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
        ("leader_id", _DICT),
        ("leader_gap", pa.float64()),
        ("field_total", pa.float64()),
        # each agent's R_i of every forecast column (eq. 30), null without a forecast
        *[(column.name, pa.float64()) for column in FORECAST_COLUMNS],
        # driven by an external controller (risknet run --controller, bridge.control)
        ("controlled", pa.bool_()),
    ]
)

#: ``forecasts``: one row per forecast time x agent x mode x horizon step
FORECASTS_SCHEMA = pa.schema(
    [
        ("step", pa.int32()),
        ("time", pa.float64()),  # [s] forecast time t
        ("agent_id", _DICT),
        ("mode", pa.int8()),
        ("prob", pa.float32()),
        ("k", pa.int8()),  # horizon step, 1..H
        ("t_ahead", pa.float32()),  # [s] k * 0.2
        ("x", pa.float64()),  # [m] mode mean at t + t_ahead
        ("y", pa.float64()),
        ("sxx", pa.float32()),  # [m^2] covariance
        ("sxy", pa.float32()),
        ("syy", pa.float32()),
    ]
)


#: columns whose NaN means "not computed at this step": written as null
NULL_WHEN_NAN = frozenset(column.name for column in FORECAST_COLUMNS)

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
        # the injected event that caused it, null if none (bridge.events.injector)
        ("event_id", pa.string()),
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
            # float32: 7 significant digits are plenty for risk values and halve
            # the size of the largest table.
            *[(name, pa.float32()) for name in measure_columns],
        ]
    )


#: The columns a query narrows a run's rows by, the only ones whose row groups carry
#: min/max statistics. A row group holds hundreds to thousands of pairs (or
#: agents), so its min and max of a measure, a position or an id span nearly the
#: whole range and let a reader skip nothing, while computing them took 21-28 % of
#: the pairs table's write (docs/performance.md).
STATISTICS_COLUMNS = ("step", "time")


def statistics_columns(schema: pa.Schema) -> list[str] | bool:
    """The columns of ``schema`` to write statistics for: :data:`STATISTICS_COLUMNS`
    where it has them; every column of a table that has neither (events)."""
    names = [name for name in STATISTICS_COLUMNS if name in schema.names]
    return names or True


def _is_dictionary(field: pa.Field) -> bool:
    return pa.types.is_dictionary(field.type)


class Vocabulary:
    """Stable int32 codes for the strings one writer sees (agent ids, lanes).

    A sink codes each step's N ids once (one dict lookup per agent) and the
    pairs' ego/other columns become integer gathers; the Arrow dictionary
    array is built once per flush from the codes and this vocabulary.
    """

    def __init__(self) -> None:
        self._index: dict[str, int] = {}
        self._words: list[str] = []  # the word of each code
        self._array: pa.Array = pa.array([], type=pa.string())  # the words so far, in Arrow

    def codes(self, values: np.ndarray) -> np.ndarray:
        """Each value's code; a new word gets the next code, in order of first appearance."""
        index = self._index
        # One pass with -1 for a new word, then only the new ones again: a step of a
        # busy scene nearly always has an arrival, and trying every value first,
        # then adding, then looking all up again took 3x as long at 5,000 agents.
        codes = np.fromiter(
            map(index.get, values, itertools.repeat(-1)), dtype=np.int32, count=len(values)
        )
        new = np.flatnonzero(codes < 0)
        if new.size:
            unseen = values[new]
            words = self._words
            for word in dict.fromkeys(unseen.tolist()):
                index[word] = len(words)
                words.append(word)
            codes[new] = np.fromiter(map(index.__getitem__, unseen), np.int32, count=new.size)
        return codes

    def code(self, word: str) -> int:
        """One value's code (a new word gets the next): :meth:`codes` for a few values."""
        code = self._index.get(word)
        if code is None:
            code = self._index[word] = len(self._words)
            self._words.append(word)
        return code

    def word(self, code: int) -> str:
        return self._words[code]

    def dictionary(self) -> pa.Array:
        """The words so far as an Arrow array (each flush takes one; only the words
        added since the last are converted)."""
        if len(self._array) < len(self._words):
            added = pa.array(self._words[len(self._array) :], type=pa.string())
            self._array = pa.concat_arrays([self._array, added])
        return self._array

    def words(self) -> np.ndarray:
        """Every word seen, at the index of its code."""
        return np.array(self._words, dtype=object)


KIND_DICTIONARY = pa.array(KIND_LABELS, type=pa.string())


def build_table(
    chunks: list[dict[str, np.ndarray]],
    schema: pa.Schema,
    dictionaries: dict[str, pa.Array] | None = None,
    *,
    consume: bool = False,
    compact: bool = False,
) -> pa.Table:
    """Concatenate per-step column chunks (numpy) into one Arrow table of ``schema``.

    Sinks keep plain numpy chunks per step and convert once per flush: the
    Arrow conversion costs far more per call than per row, so doing it once
    for hundreds of steps is what keeps the sink cheap next to SUMO. A
    dictionary column named in ``dictionaries`` holds int32 codes into that
    dictionary; any other dictionary column holds strings and is encoded here.
    With ``consume``, each column is taken out of the chunks once it is
    concatenated, so a row group's buffers and its Arrow copy are not all held
    at once (the chunks are the caller's to give up). With ``compact`` (a Parquet row
    group), a long dictionary is cut to the words the rows use (:func:`_compact`).
    """
    dictionaries = dictionaries or {}
    columns = []
    for field in schema:
        if len(chunks) == 1:  # a live step: no copy
            values = chunks[0][field.name]
        else:
            take = dict.pop if consume else dict.__getitem__
            values = np.concatenate([take(chunk, field.name) for chunk in chunks]) if chunks else []
        if field.name in dictionaries:
            codes, dictionary = np.asarray(values, dtype=np.int32), dictionaries[field.name]
            if compact:
                codes, dictionary = _compact(codes, dictionary)
            array = pa.DictionaryArray.from_arrays(pa.array(codes, type=pa.int32()), dictionary)
        elif _is_dictionary(field):
            array = pa.array(values, type=pa.string()).dictionary_encode()
            if array.type != field.type:
                array = array.cast(field.type)
        else:
            array = pa.array(values, type=field.type, from_pandas=field.name in NULL_WHEN_NAN)
        columns.append(array)
    return pa.Table.from_arrays(columns, schema=schema)


#: a dictionary longer than this is cut to the words a row group uses (see _compact)
COMPACT_DICTIONARY_ABOVE = 4096


def _compact(codes: np.ndarray, dictionary: pa.Array) -> tuple[np.ndarray, pa.Array]:
    """The codes into, and the dictionary of, the words these rows use, where the run's
    vocabulary is long: Parquet stores a column's whole dictionary in every row group,
    so a long run's groups would each carry every id seen since its start (a day at a
    busy junction: over 100,000 ids per group, where a group uses a few hundred).
    O(vocabulary + rows); short runs keep the shared dictionary as it is."""
    size = len(dictionary)
    if size <= COMPACT_DICTIONARY_ABOVE or not codes.size:
        return codes, dictionary
    used = np.zeros(size, dtype=bool)
    used[codes] = True
    keep = np.flatnonzero(used)
    if 2 * keep.size > size:  # most words in use: not worth a new dictionary
        return codes, dictionary
    remap = np.cumsum(used, dtype=np.int32) - 1  # old code -> its rank among the kept
    return remap[codes], dictionary.take(pa.array(keep, type=pa.int64()))


_KIND_NAMES = np.array(KIND_LABELS, dtype=object)


def coded_agents_columns(scores: PairScores, ids: Vocabulary, lanes: Vocabulary, rows=None):
    """Agents columns with ids, kinds and lanes as codes; also returns the id codes.
    ``rows``: see :func:`agents_columns`."""
    frame = scores.frame
    columns = agents_columns(scores, strings=False, rows=rows)
    id_codes = ids.codes(frame.agent_id)
    columns["agent_id"] = id_codes
    columns["kind"] = frame.kind.astype(np.int32)
    columns["lane"] = lanes.codes(frame.lane)
    columns["leader_id"] = ids.codes(frame.leader_id)
    return columns, id_codes


def coded_pairs_columns(
    scores: PairScores, id_codes: np.ndarray | None = None, rows=None
) -> dict[str, np.ndarray]:
    """Pairs columns with ids and kinds as codes (integer gathers, no strings);
    ``id_codes`` None: the codes are the frame's row numbers. ``rows``: see
    :func:`pairs_columns`."""
    frame, pairs = scores.frame, scores.pairs
    columns = pairs_columns(scores, strings=False, rows=rows)
    kind = frame.kind.astype(np.int32)
    columns["ego_id"] = pairs.i if id_codes is None else id_codes[pairs.i]
    columns["other_id"] = pairs.j if id_codes is None else id_codes[pairs.j]
    columns["ego_kind"] = kind[pairs.i]
    columns["other_kind"] = kind[pairs.j]
    return columns


def _step_and_time(frame, count: int, rows) -> dict[str, np.ndarray]:
    if rows is not None:
        return {"step": rows[0], "time": rows[1]}
    return {
        "step": np.full(count, frame.step, dtype=np.int32),
        "time": np.full(count, frame.time, dtype=np.float64),
    }


def agents_columns(scores: PairScores, strings: bool = True, rows=None) -> dict[str, np.ndarray]:
    """The step's agents as numpy columns of AGENTS_SCHEMA (cheap: no Arrow yet).

    ``strings=False`` leaves out the string columns (the caller codes them).
    ``rows``: each row's (step, time), for the scores of several steps at once
    (``risknet.frame.ScoredSteps``); None: the frame's own.
    """
    frame = scores.frame
    n = frame.n
    columns = _step_and_time(frame, n, rows)
    if strings:
        columns["agent_id"] = frame.agent_id
        columns["kind"] = _KIND_NAMES[frame.kind]
        columns["lane"] = frame.lane
        columns["leader_id"] = frame.leader_id
    for name in AGENT_FLOAT_COLUMNS:
        columns[name] = getattr(frame, name)
    columns["lane_pos"] = frame.lane_pos
    columns["speed_limit"] = frame.speed_limit
    columns["leader_gap"] = frame.leader_gap
    columns["field_total"] = scores.ego_totals("field")
    for column in FORECAST_COLUMNS:
        if column.name in scores.measures:
            columns[column.name] = scores.ego_totals(column.name)
        else:
            columns[column.name] = np.full(n, np.nan)
    columns["controlled"] = (
        np.zeros(n, dtype=bool) if frame.controlled is None else frame.controlled
    )
    return columns


def pairs_columns(scores: PairScores, strings: bool = True, rows=None) -> dict[str, np.ndarray]:
    """The step's scored pairs as numpy columns of ``pairs_schema(...)``; ``rows``: see
    :func:`agents_columns`."""
    frame, pairs = scores.frame, scores.pairs
    p = pairs.size
    columns = _step_and_time(frame, p, rows)
    if strings:
        kinds = _KIND_NAMES[frame.kind]
        columns["ego_id"] = frame.agent_id[pairs.i]
        columns["other_id"] = frame.agent_id[pairs.j]
        columns["ego_kind"] = kinds[pairs.i]
        columns["other_kind"] = kinds[pairs.j]
    for name, values in scores.measures.items():
        columns[name] = values.astype(np.float32, copy=False)
    for column in FORECAST_COLUMNS:  # filled only on forecast steps
        if column.name not in columns:
            columns[column.name] = np.full(p, np.nan, dtype=np.float32)
    return columns


def collisions_columns(collisions) -> dict[str, np.ndarray]:
    names = COLLISIONS_SCHEMA.names
    return {
        name: np.array(
            [getattr(c, name) for c in collisions],
            dtype=object if COLLISIONS_SCHEMA.field(name).type == pa.string() else None,
        )
        for name in names
    }


def forecast_rows(frame, forecast) -> dict[str, np.ndarray]:
    """The ``forecasts`` table's columns for one forecast (agent x mode x step)."""
    f, modes, steps = len(forecast.index), forecast.modes, forecast.steps
    count = f * modes * steps
    cov = forecast.cov.reshape(count, 2, 2)
    mean = forecast.mean.reshape(count, 2)
    k = np.tile(np.arange(1, steps + 1, dtype=np.int8), f * modes)
    return {
        "step": np.full(count, frame.step, dtype=np.int32),
        "time": np.full(count, frame.time),
        "agent_id": np.repeat(frame.agent_id[forecast.index], modes * steps),
        "mode": np.tile(np.repeat(np.arange(modes, dtype=np.int8), steps), f),
        "prob": np.repeat(forecast.prob.reshape(-1), steps).astype(np.float32),
        "k": k,
        "t_ahead": (k * forecast.dt_s).astype(np.float32),
        "x": mean[:, 0],
        "y": mean[:, 1],
        "sxx": cov[:, 0, 0].astype(np.float32),
        "sxy": cov[:, 0, 1].astype(np.float32),
        "syy": cov[:, 1, 1].astype(np.float32),
    }
