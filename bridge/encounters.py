"""Encounters: per pair of agents, the stretch of time they interact, with PET.

Post-encroachment time is a property of an encounter, not of a step, so it is
computed after a run from the stored trajectories, into its own table::

    ROOT/encounters/scenario=S/run=R/part-00000.parquet

An *encounter* is an unordered pair of agents scored in consecutive steps;
a pause of more than ``EncounterParams.gap_s`` without being scored starts a
new one. Per encounter: start and end time, steps, and the extremes of the
step measures over both orders of the pair (minimum distance, TTC, 2-D TTC
and RSS margins, maximum field and DRAC).

``pet`` [s] is measured on the sampled trajectories: the smallest time
difference |t_a - t_b| between a position of agent a and a position of agent
b whose centres lie within half the sum of the two widths, i.e. the two
footprints touch the same spot of road at times t_a and t_b. Only time
differences up to ``pet_max_s`` count (larger ones are no conflict), and only
around the encounter (its window widened by ``pet_max_s``). NaN where the two
paths never touch; 0 where the agents occupy the same spot at the same time
(a collision). The resolution is the step length. All of it is vectorised:
one KD-tree over (x, y, scaled time) per run, no loop over pairs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial import cKDTree

from bridge.sinks import partition_dir
from risknet.frame import KIND_LABELS

ENCOUNTERS_SCHEMA = pa.schema(
    [
        ("encounter_id", pa.int32()),
        ("agent_a", pa.string()),
        ("agent_b", pa.string()),
        ("kind_a", pa.string()),
        ("kind_b", pa.string()),
        ("start_time", pa.float64()),
        ("end_time", pa.float64()),
        ("steps", pa.int32()),
        ("min_distance", pa.float32()),
        ("min_ttc", pa.float32()),
        ("min_ttc_2d", pa.float32()),
        ("max_field", pa.float32()),
        ("max_drac", pa.float32()),
        ("min_rss_lon_margin", pa.float32()),
        ("min_rss_lat_margin", pa.float32()),
        ("pet", pa.float32()),
    ]
)

_PAIR_COLUMNS = ["step", "time", "ego_id", "other_id", "ego_kind", "other_kind", "distance",
                 "ttc", "ttc_2d", "field", "drac", "rss_lon_margin", "rss_lat_margin"]  # fmt: skip


@dataclass(frozen=True)
class EncounterParams:
    gap_s: float = 2.0
    """[s] a pair not scored for longer than this starts a new encounter."""
    pet_max_s: float = 10.0
    """[s] largest post-encroachment time that counts as a conflict."""


def _read(root: Path, table: str, scenario: str, run_id: str, columns: list[str]) -> pa.Table:
    folder = partition_dir(root, table, scenario, run_id)
    files = sorted(folder.glob("part-*.parquet"))
    if not files:
        return pa.schema([]).empty_table()
    return pa.concat_tables(pq.read_table(f, columns=columns) for f in files).unify_dictionaries()


def _codes(column: pa.ChunkedArray, vocabulary: np.ndarray) -> np.ndarray:
    """Integer codes into ``vocabulary`` of a (dictionary-encoded) string column."""
    column = column.combine_chunks()
    if not pa.types.is_dictionary(column.type):
        column = column.dictionary_encode()
    words = column.dictionary.to_numpy(zero_copy_only=False).astype(str)
    mapping = pd.Index(vocabulary).get_indexer(words)
    if (mapping < 0).any():
        raise ValueError(f"ids missing from the vocabulary: {words[mapping < 0][:3].tolist()}")
    return mapping[column.indices.to_numpy(zero_copy_only=False)].astype(np.int64)


def _words(column: pa.ChunkedArray) -> np.ndarray:
    column = column.combine_chunks()
    if pa.types.is_dictionary(column.type):
        column = column.dictionary
    return np.unique(column.to_numpy(zero_copy_only=False).astype(str))


def _floats(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy().astype(np.float64)


def find_encounters(
    pairs: pa.Table, vocabulary: np.ndarray, step_length: float, p: EncounterParams
) -> pd.DataFrame:
    """Group scored pairs (both orders) into encounters of unordered agent pairs."""
    if pairs.num_rows == 0:
        return pd.DataFrame({name: [] for name in ENCOUNTERS_SCHEMA.names if name != "pet"})
    ego = _codes(pairs.column("ego_id"), vocabulary)
    other = _codes(pairs.column("other_id"), vocabulary)
    kinds = np.array(KIND_LABELS)
    ego_kind = _codes(pairs.column("ego_kind"), kinds)
    other_kind = _codes(pairs.column("other_kind"), kinds)
    a, b = np.minimum(ego, other), np.maximum(ego, other)
    kind_a = np.where(ego <= other, ego_kind, other_kind)
    kind_b = np.where(ego <= other, other_kind, ego_kind)
    time = _floats(pairs, "time")
    step = pairs.column("step").to_numpy()
    order = np.lexsort((time, b, a))
    a, b, time, step = a[order], b[order], time[order], step[order]
    same_pair = (a[1:] == a[:-1]) & (b[1:] == b[:-1])
    close = np.diff(time) <= p.gap_s + 0.5 * step_length
    starts = np.flatnonzero(np.concatenate([[True], ~(same_pair & close)]))
    new_step = np.concatenate([[True], (step[1:] != step[:-1]) | ~same_pair])

    def reduce(name: str, ufunc) -> np.ndarray:
        return ufunc.reduceat(_floats(pairs, name)[order], starts)

    return pd.DataFrame({
        "encounter_id": np.arange(starts.size, dtype=np.int32),
        "agent_a": vocabulary[a[starts]],
        "agent_b": vocabulary[b[starts]],
        "kind_a": kinds[kind_a[order][starts]],
        "kind_b": kinds[kind_b[order][starts]],
        "start_time": time[starts],
        "end_time": np.maximum.reduceat(time, starts),
        "steps": np.add.reduceat(new_step.astype(np.int64), starts).astype(np.int32),
        "min_distance": reduce("distance", np.fmin),
        "min_ttc": reduce("ttc", np.fmin),
        "min_ttc_2d": reduce("ttc_2d", np.fmin),
        "max_field": reduce("field", np.fmax),
        "max_drac": reduce("drac", np.fmax),
        "min_rss_lon_margin": reduce("rss_lon_margin", np.fmin),
        "min_rss_lat_margin": reduce("rss_lat_margin", np.fmin),
        "_a": a[starts],
        "_b": b[starts],
    })  # fmt: skip


def post_encroachment_times(
    agents: pa.Table, vocabulary: np.ndarray, encounters: pd.DataFrame, p: EncounterParams
) -> np.ndarray:
    """PET [s] per encounter row (NaN where the paths never touch within pet_max_s)."""
    pet = np.full(len(encounters), np.nan)
    if agents.num_rows == 0 or encounters.empty:
        return pet
    x, y = _floats(agents, "x"), _floats(agents, "y")
    t, width = _floats(agents, "time"), _floats(agents, "width")
    ids = _codes(agents.column("agent_id"), vocabulary)
    reach = float(width.max())  # the largest half-sum of two widths
    # Chebyshev distance on (x, y, t * scale): |dx|, |dy| <= reach and |dt| <= pet_max.
    scale = reach / p.pet_max_s
    tree = cKDTree(np.column_stack([x, y, t * scale]))
    cand = tree.query_pairs(reach, p=np.inf, output_type="ndarray")
    if cand.size == 0:
        return pet
    u, v = cand[:, 0], cand[:, 1]
    keep = ids[u] != ids[v]
    u, v = u[keep], v[keep]
    touch = np.hypot(x[u] - x[v], y[u] - y[v]) <= 0.5 * (width[u] + width[v])
    u, v = u[touch], v[touch]
    if u.size == 0:
        return pet
    cands = pd.DataFrame({
        "_a": np.minimum(ids[u], ids[v]),
        "_b": np.maximum(ids[u], ids[v]),
        "t_first": np.minimum(t[u], t[v]),
        "t_last": np.maximum(t[u], t[v]),
    })  # fmt: skip
    windows = encounters[["encounter_id", "_a", "_b", "start_time", "end_time"]]
    joined = cands.merge(windows, on=["_a", "_b"])
    inside = (joined.t_last >= joined.start_time - p.pet_max_s) & (
        joined.t_first <= joined.end_time + p.pet_max_s
    )
    joined = joined[inside]
    best = (joined.t_last - joined.t_first).groupby(joined.encounter_id).min()
    pet[best.index.to_numpy()] = best.to_numpy()
    return pet


def write_encounters(
    root: str | Path,
    scenario: str,
    run_id: str,
    step_length: float,
    params: EncounterParams | None = None,
) -> int:
    """Compute the run's encounters from its stored pairs and agents; return how many."""
    p = params or EncounterParams()
    root = Path(root)
    pairs = _read(root, "pairs", scenario, run_id, _PAIR_COLUMNS)
    agents = _read(root, "agents", scenario, run_id, ["time", "agent_id", "x", "y", "width"])
    vocabulary = _words(agents.column("agent_id")) if agents.num_rows else np.array([], str)
    encounters = find_encounters(pairs, vocabulary, step_length, p)
    encounters["pet"] = post_encroachment_times(agents, vocabulary, encounters, p)
    table = pa.Table.from_pandas(
        encounters[ENCOUNTERS_SCHEMA.names], schema=ENCOUNTERS_SCHEMA, preserve_index=False
    )
    folder = partition_dir(root, "encounters", scenario, run_id)
    folder.mkdir(parents=True, exist_ok=True)
    tmp, final = folder / ".part-00000.parquet.tmp", folder / "part-00000.parquet"
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, final)
    return table.num_rows
