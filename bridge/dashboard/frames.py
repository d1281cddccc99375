"""One step as the page draws it: agents with a value of the chosen measure, top pairs.

Pure functions of the step's ``agents`` and ``pairs`` tables (the Parquet
columns, from Zenoh or from Parquet), vectorised over agents and pairs:

- each agent's value of the measure: the agents table's own column where the
  engine defines a per-agent total (``field`` -> ``field_total``, the paper's
  eq. (5); ``risk_forecast`` -> R_i, eq. (30)), else the riskiest value of
  the pairs in which the agent is the ego (max, or min for a measure where
  smaller is riskier: TTC, headway, margins);
- the top-N pairs: one per unordered pair (its riskier order), riskiest first;
- the colour levels: from ``safe`` to ``danger`` in the measure's direction
  (fixed levels where the literature has a convention, else from the data).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

#: measures whose per-agent value is a column of the agents table
AGENT_COLUMNS = {"field": "field_total", "risk_forecast": "risk_forecast"}

#: (safe, danger, log scale) per measure. TTC 1.5 s is the usual conflict label and
#: the default alert, the field's default alert is 20000 N, 0.5 s headway and a
#: DRAC of 3.35 m/s^2 are the usual critical levels (docs/references.md); a
#: negative RSS margin is unsafe by definition. Other measures: from the data.
COLOUR_LEVELS: dict[str, tuple[float, float, bool]] = {
    "field": (1_000.0, 20_000.0, True),
    "ttc": (4.5, 1.5, False),
    "ttc_2d": (4.5, 1.5, False),
    "thw": (2.0, 0.5, False),
    "drac": (0.5, 3.35, False),
    "rss_lon_margin": (10.0, 0.0, False),
    "rss_lat_margin": (2.0, 0.0, False),
    "distance": (30.0, 2.0, False),
}

AGENT_FIELDS = ("x", "y", "heading", "length", "width")


@dataclass(frozen=True)
class MeasureInfo:
    name: str
    unit: str
    higher_is_riskier: bool


class BadMeasure(ValueError):
    """The measure asked for is a column that holds no numbers (user input)."""


def _numeric(data_type: pa.DataType) -> bool:
    """Whether a column can be read as floats (strings, ids and lists cannot)."""
    return (
        pa.types.is_integer(data_type) or pa.types.is_floating(data_type)
        or pa.types.is_boolean(data_type) or pa.types.is_decimal(data_type)
    )  # fmt: skip


def measure_infos(pairs_schema: pa.Schema) -> dict[str, MeasureInfo]:
    """The ranked measures of a pairs table (a direction in its ``risknet.columns``
    metadata, or the registry's for a table read from Parquet).

    The metadata comes from whoever published the table on Zenoh: an entry that is not
    an object, or a column that holds no numbers, is no measure (it could not be drawn)."""
    meta = (pairs_schema.metadata or {}).get(b"risknet.columns")
    if meta:
        try:
            info = json.loads(meta)
        except ValueError:
            info = {}
        if not isinstance(info, dict):
            info = {}
    else:
        from risknet.measures import COLUMNS

        info = {
            n: {"unit": c.unit, "higher_is_riskier": c.higher_is_riskier}
            for n, c in COLUMNS.items()
        }
    measures = {}
    for column in pairs_schema:
        entry = info.get(column.name)
        if (
            isinstance(entry, dict)
            and entry.get("higher_is_riskier") is not None
            and _numeric(column.type)
        ):
            unit = entry.get("unit")
            measures[column.name] = MeasureInfo(
                column.name, unit if isinstance(unit, str) else "",
                bool(entry["higher_is_riskier"]),
            )  # fmt: skip
    return measures


def _strings(column: pa.ChunkedArray | pa.Array) -> pa.Array:
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_dictionary(array.type):
        array = array.dictionary_decode()
    return array.cast(pa.string())


def _floats(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False).astype(np.float64, copy=False)


def _json_values(values: np.ndarray, digits: int) -> list:
    """Rounded floats; NaN and infinity as None (JSON has neither)."""
    out = np.round(values, digits).tolist()
    finite = np.isfinite(values)
    if finite.all():
        return out
    return [v if ok else None for v, ok in zip(out, finite.tolist(), strict=True)]


def riskiness(values: np.ndarray, higher_is_riskier: bool) -> np.ndarray:
    """A key where larger is riskier; NaN (undefined) ranks last."""
    key = values if higher_is_riskier else -values
    return np.where(np.isnan(key), -np.inf, key)


def agent_values(
    agents: pa.Table, pairs: pa.Table, measure: str, higher_is_riskier: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(values, ego_rows, other_rows)``: each agent's value of ``measure`` (NaN: none)
    and each pair's agent rows (-1 where a pair's agent is not in ``agents``)."""
    ids = _strings(agents.column("agent_id"))
    ego = pc.index_in(_strings(pairs.column("ego_id")), value_set=ids)
    other = pc.index_in(_strings(pairs.column("other_id")), value_set=ids)
    ego_rows = ego.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)
    other_rows = other.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)
    column = AGENT_COLUMNS.get(measure)
    if column is not None and column in agents.column_names:
        return _floats(agents, column), ego_rows, other_rows
    values = np.full(agents.num_rows, np.nan)
    if measure in pairs.column_names and pairs.num_rows:
        pair_values = _floats(pairs, measure)
        ok = (ego_rows >= 0) & ~np.isnan(pair_values)
        reduce = np.fmax if higher_is_riskier else np.fmin
        reduce.at(values, ego_rows[ok], pair_values[ok])
    return values, ego_rows, other_rows


def top_pairs(
    pair_values: np.ndarray, ego_rows: np.ndarray, other_rows: np.ndarray,
    higher_is_riskier: bool, n: int,
) -> np.ndarray:  # fmt: skip
    """Row numbers of the ``n`` riskiest pairs, one per unordered pair, riskiest first
    (pairs with an undefined value or an agent missing from the step are left out)."""
    key = riskiness(pair_values, higher_is_riskier)
    usable = np.flatnonzero(np.isfinite(key) & (ego_rows >= 0) & (other_rows >= 0))
    order = usable[np.argsort(-key[usable], kind="stable")]
    low, high = (
        np.minimum(ego_rows[order], other_rows[order]),
        np.maximum(ego_rows[order], other_rows[order]),
    )
    _, first = np.unique(low * (int(high.max(initial=0)) + 1) + high, return_index=True)
    return order[np.sort(first)][:n]


def colour_levels(
    measure: str, values: np.ndarray, higher_is_riskier: bool
) -> tuple[float, float, bool]:
    """``(safe, danger, log)``: the colour scale runs from safe (green) to danger (red)."""
    if measure in COLOUR_LEVELS:
        return COLOUR_LEVELS[measure]
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return (0.0, 1.0, False)
    lo, hi = (
        np.percentile(finite, [50, 99]) if higher_is_riskier else np.percentile(finite, [50, 1])
    )
    log = bool(finite.min() > 0 and finite.max() > 100 * max(finite.min(), 1e-12))
    if lo == hi:
        hi = lo + (1.0 if higher_is_riskier else -1.0)
    return (float(lo), float(hi), log)


def frame_message(
    run_id: str,
    agents: pa.Table,
    pairs: pa.Table,
    measure: str,
    top: int = 10,
    measures: dict[str, MeasureInfo] | None = None,
) -> dict:
    """The ``frame`` message of one step (what the page draws; docs/dashboard.md).

    :class:`BadMeasure` when ``measure`` is a pairs column that holds no numbers (an id);
    a measure the table does not have is drawn grey (no values), like a step without it."""
    if measure in pairs.column_names and not _numeric(pairs.schema.field(measure).type):
        raise BadMeasure(f"measure {measure!r}: that column of the pairs table holds no numbers")
    measures = measure_infos(pairs.schema) if measures is None else measures
    info = measures.get(measure) or MeasureInfo(measure, "", True)
    values, ego_rows, other_rows = agent_values(agents, pairs, measure, info.higher_is_riskier)
    if measure in pairs.column_names and pairs.num_rows:
        pair_values = _floats(pairs, measure)
        chosen = top_pairs(pair_values, ego_rows, other_rows, info.higher_is_riskier, top)
    else:
        pair_values, chosen = np.zeros(0), np.zeros(0, dtype=np.int64)
    step, sim_time = _step_and_time(agents, pairs)
    ids = _strings(agents.column("agent_id")).to_pylist()
    kinds = _strings(agents.column("kind")).to_pylist()
    safe, danger, log = colour_levels(measure, values, info.higher_is_riskier)
    return {
        "type": "frame",
        "run": run_id,
        "step": step,
        "time": sim_time,
        "measure": measure,
        "unit": info.unit,
        "higher_is_riskier": info.higher_is_riskier,
        "levels": {"safe": safe, "danger": danger, "log": log},
        "measures": sorted(measures),
        "pairs": pairs.num_rows,
        "agents": {
            "id": ids,
            "kind": kinds,
            **{f: _json_values(_floats(agents, f), 3) for f in AGENT_FIELDS},
            "value": _json_values(values, 4),
        },
        "top": [
            {
                "ego": ids[ego_rows[k]],
                "other": ids[other_rows[k]],
                "a": int(ego_rows[k]),
                "b": int(other_rows[k]),
                "value": _json_values(pair_values[k : k + 1], 4)[0],
            }
            for k in chosen.tolist()
        ],
    }


def _step_and_time(agents: pa.Table, pairs: pa.Table) -> tuple[int | None, float | None]:
    for table in (agents, pairs):
        if table.num_rows:
            return int(table.column("step")[0].as_py()), float(table.column("time")[0].as_py())
    meta = agents.schema.metadata or {}
    step = meta.get(b"risknet.step")
    sim_time = meta.get(b"risknet.time")
    return (
        None if step is None else int(step),
        None if sim_time is None else float(sim_time),
    )


def pair_rows(table: pa.Table, ego: str, other: str) -> pa.Table:
    """The rows of one ordered pair (ego, other) in a pairs table."""
    mask = pc.and_(
        pc.equal(_strings(table.column("ego_id")), ego),
        pc.equal(_strings(table.column("other_id")), other),
    )
    return table.filter(mask)


def pair_series(tables: Sequence[pa.Table], ego: str, other: str, columns: Sequence[str]) -> dict:
    """The ``pair`` message: one ordered pair's ``columns`` over ``tables`` (steps)."""
    parts = [pair_rows(t, ego, other) for t in tables]
    parts = [p for p in parts if p.num_rows]
    times: list[float] = []
    series: dict[str, list] = {c: [] for c in columns}
    if parts:
        rows = pa.concat_tables(parts, promote_options="permissive")
        times = [round(t, 3) for t in rows.column("time").to_pylist()]
        for c in columns:
            if c in rows.column_names:
                series[c] = _json_values(_floats(rows, c), 5)
            else:
                series[c] = [None] * len(times)
    return {"type": "pair", "ego": ego, "other": other, "time": times, "series": series}
