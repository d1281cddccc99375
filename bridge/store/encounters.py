"""Encounters: per pair of agents, the stretch of time they interact, with PET.

Encounters are grouped while the run steps (``EncounterTracker``, fed by the
Parquet sink with each row group's coded pairs: one compiled pass per group
that folds each row into its encounter in a hash table of the open ones, no
read-back of the pairs table). Post-encroachment time is a
property of an encounter, not of a step, but it only depends on positions a
bounded time apart, so the tracker computes it as the run goes too, in time
slabs of the agents' positions once they can no longer change (one compiled
pass over a grid of the points, ``post_encroachment_times`` on a stored
table). The end of a run writes both into their own table::

    ROOT/encounters/scenario=S/run=R/part-00000.parquet

An *encounter* is an unordered pair of agents scored in consecutive steps;
a pause of more than ``EncounterParams.gap_s`` without being scored starts a
new one. Per encounter: start and end time, steps, and the extremes of the
step measures over both orders of the pair (minimum distance, TTC, 2-D TTC
and RSS margins, maximum field and DRAC), and ``conflict_type``.

``conflict_type`` follows FHWA SSAM's convention (docs/references.md): the
angle between the two agents' headings at the encounter's most critical step
(the first step of its minimum 2-D TTC; where that is never finite, of its
minimum distance) classifies it as ``rear-end`` (below 30 deg), ``crossing``
(above 85 deg) or ``lane-change`` (in between). On the run's path the tracker
keeps the angle of the pair's rows at that step (the sink hands it each row's
angle); on a stored table ``conflict_types`` reads the headings of the agents
table at the critical time.

``pet`` [s] is measured on the sampled trajectories: the smallest time
difference |t_a - t_b| between a position of agent a and a position of agent
b whose centres lie within half the sum of the two widths, i.e. the two
footprints touch the same spot of road at times t_a and t_b. Only time
differences up to ``pet_max_s`` count (larger ones are no conflict), and only
around the encounter (its window widened by ``pet_max_s``). NaN where the two
paths never touch; 0 where the agents occupy the same spot at the same time
(a collision). The resolution is the step length.

``find_encounters`` and ``post_encroachment_times_reference`` (a KD-tree over
(x, y, scaled time) and a pandas join) compute the same from stored tables;
they are the definition the tests hold the fast path to, and
``write_encounters`` recomputes a stored run's table with them. The run-time
path exists because that read-back is slow at the end of a run: about 20x the
run-time path's cost on a 380-vehicle highway run (docs/performance.md).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bridge.store.layout import partition_dir, temporary_path
from risknet.compiled import KernelSet
from risknet.frame import KIND_LABELS

if TYPE_CHECKING:
    import pandas as pd

KERNELS = KernelSet(__name__)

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
        ("conflict_type", pa.string()),  # rear-end | lane-change | crossing (SSAM's angles)
    ]
)

_PAIR_COLUMNS = ["step", "time", "ego_id", "other_id", "ego_kind", "other_kind", "distance",
                 "ttc", "ttc_2d", "field", "drac", "rss_lon_margin", "rss_lat_margin"]  # fmt: skip
# the extremes an encounter keeps of each step measure (both groupers use these)
_MIN_COLUMNS = ("distance", "ttc", "ttc_2d", "rss_lon_margin", "rss_lat_margin")
_MAX_COLUMNS = ("field", "drac")
_AGG_NAMES = {"distance": "min_distance", "ttc": "min_ttc", "ttc_2d": "min_ttc_2d",
              "rss_lon_margin": "min_rss_lon_margin", "rss_lat_margin": "min_rss_lat_margin",
              "field": "max_field", "drac": "max_drac"}  # fmt: skip
# the minima whose time an encounter keeps: its critical step is the first step of the
# minimum 2-D TTC, else (never finite) of the minimum distance
_ARG_COLUMNS = ("ttc_2d", "distance")
#: SSAM's conflict-angle limits [deg]: rear-end below the first, crossing above the second
REAR_END_MAX_DEG = 30.0
CROSSING_MIN_DEG = 85.0
CONFLICT_TYPES = ("rear-end", "lane-change", "crossing")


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
    known = np.asarray(vocabulary).astype(str)
    mapping = np.full(words.size, -1, dtype=np.int64)
    if known.size:
        order = np.argsort(known, kind="stable")
        at = order[np.minimum(np.searchsorted(known, words, sorter=order), known.size - 1)]
        mapping = np.where(known[at] == words, at, -1)
    if (mapping < 0).any():
        raise ValueError(f"ids missing from the vocabulary: {words[mapping < 0][:3].tolist()}")
    return mapping[column.indices.to_numpy(zero_copy_only=False)]


def _words(column: pa.ChunkedArray) -> np.ndarray:
    column = column.combine_chunks()
    if pa.types.is_dictionary(column.type):
        column = column.dictionary
    return np.unique(column.to_numpy(zero_copy_only=False).astype(str))


def _floats(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy().astype(np.float64, copy=False)


@dataclass(frozen=True)
class AgentPoints:
    """The agents rows that PET and the conflict types read, as numpy columns:
    ``code`` (int32) indexes the run's vocabulary of agent ids."""

    time: np.ndarray | None
    code: np.ndarray | None
    x: np.ndarray | None
    y: np.ndarray | None
    width: np.ndarray | None
    heading: np.ndarray | None

    @classmethod
    def of_table(
        cls, agents: pa.Table, vocabulary: np.ndarray, fields: tuple[str, ...]
    ) -> AgentPoints:
        """The ``fields`` of an agents table (the others None)."""
        return cls(*(
            _point_column(agents, field, vocabulary) if field in fields else None
            for field in _POINT_FIELDS
        ))  # fmt: skip

    def __len__(self) -> int:
        return self.time.size

    def take(self, index: np.ndarray | slice) -> AgentPoints:
        return AgentPoints(
            *(None if (c := getattr(self, f)) is None else c[index] for f in _POINT_FIELDS)
        )


_POINT_FIELDS = ("time", "code", "x", "y", "width", "heading")


def _point_column(agents: pa.Table, field: str, vocabulary: np.ndarray) -> np.ndarray:
    if field == "code":
        return _codes(agents.column("agent_id"), vocabulary).astype(np.int32)
    return _floats(agents, field)


# Encounters travel between the steps below as columns: a dict of numpy arrays on the
# run's path (which loads no pandas), a DataFrame on the reference path.
Columns = Mapping[str, np.ndarray]


def _rows(encounters: Columns | pd.DataFrame) -> int:
    return len(encounters["start_time"])


def _array(encounters: Columns | pd.DataFrame, name: str, dtype) -> np.ndarray:
    return np.asarray(encounters[name], dtype=dtype)


def find_encounters(
    pairs: pa.Table, vocabulary: np.ndarray, step_length: float, p: EncounterParams
) -> pd.DataFrame:
    """Group scored pairs (both orders) into encounters of unordered agent pairs."""
    import pandas as pd

    if pairs.num_rows == 0:
        names = [n for n in ENCOUNTERS_SCHEMA.names if n not in ("pet", "conflict_type")]
        return pd.DataFrame({name: [] for name in [*names, "_a", "_b", "_critical_time"]})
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

    def first_time_of_min(name: str) -> np.ndarray:
        values = _floats(pairs, name)[order]
        lowest = np.fmin.reduceat(values, starts)
        group = np.repeat(np.arange(starts.size), np.diff(np.append(starts, values.size)))
        at_min = np.where(values == lowest[group], time, np.inf)  # NaN equals nothing
        first = np.minimum.reduceat(at_min, starts)
        return np.where(np.isinf(first), np.nan, first)

    min_ttc_2d = reduce("ttc_2d", np.fmin)
    critical = np.where(
        np.isfinite(min_ttc_2d), first_time_of_min("ttc_2d"), first_time_of_min("distance")
    )
    return pd.DataFrame({
        "encounter_id": np.arange(starts.size, dtype=np.int32),
        "agent_a": vocabulary[a[starts]],
        "agent_b": vocabulary[b[starts]],
        "kind_a": kinds[kind_a[order][starts]],
        "kind_b": kinds[kind_b[order][starts]],
        "start_time": time[starts],
        "end_time": np.maximum.reduceat(time, starts),
        "steps": np.add.reduceat(new_step.astype(np.int64), starts).astype(np.int32),
        **{_AGG_NAMES[c]: reduce(c, np.fmin) for c in _MIN_COLUMNS},
        **{_AGG_NAMES[c]: reduce(c, np.fmax) for c in _MAX_COLUMNS},
        "_a": a[starts],
        "_b": b[starts],
        "_critical_time": critical,
    })  # fmt: skip


def conflict_angles_deg(heading_a: np.ndarray, heading_b: np.ndarray) -> np.ndarray:
    """The angle [deg, 0..180] between two headings [rad] (1-D); the same bits in either
    order (the run finds it from a pair's rows in whichever order they come)."""
    a = np.ascontiguousarray(heading_a, dtype=np.float64)
    b = np.ascontiguousarray(heading_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:  # the kernel does not check its bounds
        raise ValueError(f"headings of shapes {a.shape} and {b.shape}: expected two equal 1-D")
    out = np.empty(a.shape[0], dtype=np.float64)
    _conflict_angles(a, b, out)
    return out


@KERNELS.kernel(inline="always")
def _angle_deg(a, b):
    """The angle [deg, 0..180] between headings a and b [rad]; NaN stays NaN."""
    full = 2.0 * math.pi
    turn = abs(a - b) % full
    other = full - turn
    return (turn if turn <= other else other) * (180.0 / math.pi)


@KERNELS.kernel("void(float64[:], float64[:], float64[:])")
def _conflict_angles(heading_a, heading_b, out):
    """One pass for what numpy did in six."""
    for k in range(out.shape[0]):
        out[k] = _angle_deg(heading_a[k], heading_b[k])


def pair_conflict_angles_deg(i: np.ndarray, j: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """:func:`conflict_angles_deg` of ``heading[i]`` and ``heading[j]`` (rows of pairs),
    the same bits, without the two gathered copies."""
    i = np.ascontiguousarray(i, dtype=np.int32)
    j = np.ascontiguousarray(j, dtype=np.int32)
    heading = np.ascontiguousarray(heading, dtype=np.float64)
    n = heading.shape[0]
    if i.shape != j.shape or i.ndim != 1 or (i.size and max(i.max(), j.max()) >= n):
        raise ValueError(f"pairs of shapes {i.shape} and {j.shape} over {n} headings")
    if i.size and min(i.min(), j.min()) < 0:
        raise ValueError("negative agent rows")
    out = np.empty(i.shape[0], dtype=np.float64)
    _pair_conflict_angles(i, j, heading, out)
    return out


@KERNELS.kernel("void(int32[:], int32[:], float64[:], float64[:])")
def _pair_conflict_angles(i, j, heading, out):
    """The angle of every pair row, 26,000 a batch at the default intersection."""
    for k in range(out.shape[0]):
        out[k] = _angle_deg(heading[i[k]], heading[j[k]])


def classify_conflict_angles(angle_deg: np.ndarray) -> np.ndarray:
    """SSAM's conflict types from conflict angles [deg] (None where the angle is NaN)."""
    angle_deg = np.asarray(angle_deg, dtype=np.float64)
    out = np.full(angle_deg.shape, None, dtype=object)
    out[angle_deg < REAR_END_MAX_DEG] = "rear-end"
    out[(angle_deg >= REAR_END_MAX_DEG) & (angle_deg <= CROSSING_MIN_DEG)] = "lane-change"
    out[angle_deg > CROSSING_MIN_DEG] = "crossing"
    return out


def conflict_types(
    agents: pa.Table, vocabulary: np.ndarray, encounters: Columns | pd.DataFrame
) -> np.ndarray:
    """Per encounter row, its SSAM conflict type from the two agents' headings in
    ``agents`` at ``_critical_time`` (None where either agent has no row then).

    ``encounters`` needs ``_a``, ``_b`` (codes into ``vocabulary``) and
    ``_critical_time``; the times are those of the pairs rows, written from the
    same frame as the agents rows, so they match exactly."""
    n = _rows(encounters)
    if n == 0 or len(agents) == 0:
        return np.full(n, None, dtype=object)
    points = AgentPoints.of_table(agents, vocabulary, ("time", "code", "heading"))
    critical = _array(encounters, "_critical_time", np.float64)
    grid = np.unique(critical[np.isfinite(critical)])
    if grid.size == 0:
        return np.full(n, None, dtype=object)
    # one key per (agent, critical time) asked for; a NaN time sorts past the grid
    # (slot grid.size), which no agents row has
    asked = np.concatenate([_array(encounters, "_a", np.int64), _array(encounters, "_b", np.int64)])
    slots = grid.size + 1
    asked = asked * slots + np.searchsorted(grid, np.concatenate([critical, critical]))
    wanted, inverse = np.unique(asked, return_inverse=True)
    heading = np.full(wanted.size, np.nan)
    # the rows in chunks: a long run's agents are the end of its memory peak otherwise
    for lo in range(0, len(points.time), _CHUNK_ROWS):
        rows = slice(lo, lo + _CHUNK_ROWS)
        t = points.time[rows]
        slot = np.minimum(np.searchsorted(grid, t), grid.size - 1)
        key = points.code[rows].astype(np.int64) * slots + slot
        pos = np.minimum(np.searchsorted(wanted, key), wanted.size - 1)
        hit = (grid[slot] == t) & (wanted[pos] == key)
        heading[pos[hit]] = points.heading[rows][hit]
    heading = heading[inverse]
    return classify_conflict_angles(conflict_angles_deg(heading[:n], heading[n:]))


_CHUNK_ROWS = 1 << 16


def post_encroachment_times_reference(
    agents: pa.Table, vocabulary: np.ndarray, encounters: pd.DataFrame, p: EncounterParams
) -> np.ndarray:
    """PET [s] per encounter row (NaN where the paths never touch within pet_max_s).

    The reference: a KD-tree over (x, y, scaled time) and a pandas join; the
    compiled ``post_encroachment_times`` must give the same values."""
    import pandas as pd
    from scipy.spatial import cKDTree

    pet = np.full(len(encounters), np.nan)
    if agents.num_rows == 0 or encounters.empty:
        return pet
    x, y = (_pet_position(_floats(agents, name)).astype(np.float64) for name in ("x", "y"))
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


# -- PET, compiled -----------------------------------------------------------------


def _pet_position(values: np.ndarray) -> np.ndarray:
    """Positions as PET reads them, on every path: float32, 0.25 mm apart at 2 km from
    the origin and 2 mm at 20 km, far below the footprints' metres. They are most of
    what the run holds for PET (30 s of a 5,000-vehicle city), in 8 bytes a point
    instead of 16."""
    return np.asarray(values, dtype=np.float32)


@KERNELS.kernel(
    "void(int64[:], int64[:], int64[:], float64[:], float64[:], float64[:], float64[:], "
    "int64[:], int64, int64[:], float64[:], float64[:], float64, float64, float64[:])"
)
def _pet_kernel(
    cell_keys, cell_start, neighbour_offsets, t, x, y, w, agent, n_agents,
    enc_keys, enc_start, enc_end, pet_max, t_from, pet,
):  # fmt: skip
    """For every point p from ``t_from`` on and every earlier-or-simultaneous point q of
    another agent in the 3 x 3 cells around p's cell (points sorted by cell, then
    time) with |t_p - t_q| <= pet_max whose footprints touch, lower ``pet`` of the
    encounters of that pair whose window (widened by pet_max) holds the two times."""
    n_cells = cell_keys.shape[0]
    for c in range(n_cells):
        for off in neighbour_offsets:
            nk = cell_keys[c] + off
            k = np.searchsorted(cell_keys, nk)
            if k >= n_cells or cell_keys[k] != nk:
                continue
            q_lo, q_hi = cell_start[k], cell_start[k + 1]
            for ip in range(cell_start[c], cell_start[c + 1]):
                tp = t[ip]
                if tp < t_from:  # a partner only: its own turn was the slab before
                    continue
                # the neighbour cell's points are in time order: start at tp - pet_max
                q0 = q_lo + np.searchsorted(t[q_lo:q_hi], tp - pet_max - 1e-9)
                for iq in range(q0, q_hi):
                    tq = t[iq]
                    if tq > tp:
                        break
                    if agent[iq] == agent[ip]:
                        continue
                    dx = x[ip] - x[iq]
                    dy = y[ip] - y[iq]
                    half = 0.5 * (w[ip] + w[iq])
                    if dx * dx + dy * dy > half * half:
                        continue
                    a = min(agent[ip], agent[iq])
                    b = max(agent[ip], agent[iq])
                    key = a * n_agents + b
                    e = np.searchsorted(enc_keys, key)
                    while e < enc_keys.shape[0] and enc_keys[e] == key:
                        if tp >= enc_start[e] - pet_max and tq <= enc_end[e] + pet_max:
                            if tp - tq < pet[e]:
                                pet[e] = tp - tq
                        e += 1


#: [s] PET runs over the trajectories in slabs of this many seconds (each with the
#: pet_max_s before it as partners), so that its arrays hold a slab, not the whole run.
#: Shorter slabs repeat those partners more often than they save: on a 5,000-vehicle
#: city 10 s holds 28 % less than 20 s for 6-12 % more time, 5 s 41 % less for 25 % more.
PET_SLAB_S = 10.0


def post_encroachment_times(
    agents: pa.Table,
    vocabulary: np.ndarray,
    encounters: Columns | pd.DataFrame,
    p: EncounterParams,
) -> np.ndarray:
    """PET [s] per encounter row (NaN where the paths never touch within pet_max_s).

    ``encounters`` needs the columns ``_a``, ``_b`` (codes into ``vocabulary``),
    ``start_time`` and ``end_time``. The points are taken in time slabs of
    :data:`PET_SLAB_S`; within one, they go into square cells as wide as the widest
    agent, so touching footprints are always in neighbouring cells."""
    n = _rows(encounters)
    pet = np.full(n, np.inf)
    if len(agents) == 0 or n == 0:
        return np.full(n, np.nan)
    points = AgentPoints.of_table(agents, vocabulary, ("time", "code", "x", "y", "width"))
    if (np.diff(points.time) < 0).any():  # a run writes its rows in step order; others may not
        points = points.take(np.argsort(points.time, kind="stable"))
    time = points.time
    x, y = _pet_position(points.x), _pet_position(points.y)
    n_agents = np.int64(max(len(vocabulary), 1))
    ea, eb = _array(encounters, "_a", np.int64), _array(encounters, "_b", np.int64)
    enc_keys = np.minimum(ea, eb) * n_agents + np.maximum(ea, eb)  # codes need not sort as ids
    enc_order = np.argsort(enc_keys, kind="stable")
    enc_keys = enc_keys[enc_order]
    enc_start = _array(encounters, "start_time", np.float64)[enc_order]
    enc_end = _array(encounters, "end_time", np.float64)[enc_order]
    pet_sorted = pet[enc_order]
    pet_max = float(p.pet_max_s)
    slabs = int((time[-1] - time[0]) // PET_SLAB_S) + 1
    bounds = np.append(time[0] + PET_SLAB_S * np.arange(slabs), np.inf)
    for t_from, t_to in zip(bounds[:-1], bounds[1:], strict=True):
        first = np.searchsorted(time, t_from, side="left")
        hi = np.searchsorted(time, t_to, side="left")
        if first == hi:  # no point of its own (nobody there for a while): nothing to do
            continue
        lo = np.searchsorted(time, t_from - pet_max - 1e-9)  # the partners before it
        piece = _Points(time[lo:hi], points.code[lo:hi], x[lo:hi], y[lo:hi],
                        points.width[lo:hi])  # fmt: skip
        _pet_in_strips([piece], float(t_from), n_agents, enc_keys, enc_start, enc_end,
                       pet_max, pet_sorted)  # fmt: skip
    pet[enc_order] = pet_sorted
    pet[np.isinf(pet)] = np.nan
    return pet


#: PET takes a slab's points in strips of x of about this many points (each with a
#: margin of the widest agent), so that the sorted copies its pass makes (~70 bytes a
#: point) hold a strip, not the slab: a slab of a 5,000-vehicle city is ~1 M points,
#: and its pass raised the run's resident memory by 50-70 MiB at once. Strips of
#: 65,536 points cost the 5,000-vehicle city's passes no measurable time.
PET_STRIP_POINTS = 1 << 16


@dataclass(frozen=True)
class _Points:
    """Some of a slab's points: time, code, x, y and width (views where they can be)."""

    time: np.ndarray
    code: np.ndarray
    x: np.ndarray
    y: np.ndarray
    width: np.ndarray

    def take(self, at: np.ndarray) -> tuple[np.ndarray, ...]:
        return self.time[at], self.code[at], self.x[at], self.y[at], self.width[at]

    def widest(self) -> float:
        return float(self.width.max())


def _pet_in_strips(pieces, t_from, n_agents, enc_keys, enc_start, enc_end, pet_max,
                   pet) -> None:  # fmt: skip
    """:func:`_pet_slab` over ``pieces`` (objects with ``x``, ``take(at)`` and
    ``widest()``: a slab's points from ``t_from - pet_max`` on), one strip of x at a
    time. A strip holds the points of its core and of a margin below it as wide as
    the widest agent: touching footprints are nearer than that, so the lower-x point
    of a touch lies in the strip whose core holds the other, and the pass meets every
    pair of a strip's points. A touch within a margin may be found twice; PET keeps
    the smaller time, so it counts once."""
    pieces = [piece for piece in pieces if piece.x.size]
    total = sum(piece.x.size for piece in pieces)
    if total == 0:
        return
    strips = -(-total // PET_STRIP_POINTS)
    if strips == 1:
        edges = np.array([-np.inf, np.inf])
    else:
        # cuts at quantiles of x, from every k-th point: strips of about equal size
        step = max(total // (256 * strips), 1)
        sample = np.concatenate([piece.x[::step] for piece in pieces])
        cuts = np.unique(np.quantile(sample, np.arange(1, strips) / strips))
        edges = np.concatenate(([-np.inf], cuts, [np.inf]))
    margin = max(piece.widest() for piece in pieces)
    everything = slice(None)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        taken = [
            piece.take(everything if len(edges) == 2 else
                       np.flatnonzero((piece.x >= lo - margin) & (piece.x < hi)))
            for piece in pieces
        ]  # fmt: skip
        strip = [np.concatenate(c) if len(taken) > 1 else c[0]
                 for c in zip(*taken, strict=True)]  # fmt: skip
        del taken
        if strip[0].size and strip[0].max() >= t_from:  # a point of its own
            _pet_slab(strip, t_from, n_agents, enc_keys, enc_start, enc_end, pet_max, pet)


def _pet_slab(points: list[np.ndarray], t_from, n_agents, enc_keys, enc_start, enc_end, pet_max,
              pet) -> None:  # fmt: skip
    """Lower ``pet`` (per encounter, sorted by ``enc_keys`` = a * n_agents + b) with the
    touches whose later point lies at or after ``t_from``. ``points`` (time, code, x, y,
    width; emptied here, so that each column's sorted copy replaces it) are those from
    ``t_from - pet_max`` on, time-sorted; they go into square cells as wide as the
    widest agent, so touching footprints are always in neighbouring cells."""
    t, code, x, y, width = points
    points.clear()
    cell = max(float(width.max()), 1e-3)
    ny = int(np.floor((y.max() - y.min()) / cell)) + 3  # a free row on both sides
    keys = (np.floor((x - x.min()) / cell).astype(np.int64) + 1) * ny
    keys += np.floor((y - y.min()) / cell).astype(np.int64) + 1
    order = np.lexsort((t, keys))
    keys = keys[order]
    cell_first = np.flatnonzero(np.diff(keys, prepend=keys[0] - 1))
    cell_keys = keys[cell_first]
    cell_start = np.append(cell_first, keys.size).astype(np.int64)
    del keys, cell_first
    t, width = t[order], width[order]
    x, y = x[order].astype(np.float64), y[order].astype(np.float64)  # the kernel's type
    code = code[order].astype(np.int64)
    del order
    offsets = np.array([dx * ny + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.int64)
    _pet_kernel(cell_keys, cell_start, offsets, t, x, y, width, code, np.int64(n_agents),
                enc_keys, enc_start, enc_end, pet_max, t_from, pet)  # fmt: skip


# -- grouping while the run steps ---------------------------------------------------
#
# The open encounters are dense rows (a free list takes back the rows of closed ones),
# found through a hash index keyed by the pair (open addressing, linear probing): each
# row of a step finds its encounter and folds into it where it is, so a step costs its
# rows, not the open encounters. A sorted array merged with each step's sorted rows
# copied every open encounter at every step instead: 35-37 ms a step against 11 ms on
# 200 steps of a 5,000-vehicle city (docs/performance.md). The index, not the rows,
# is kept at most half full: rows in the index's slots held 2-4x the open encounters,
# 50-100 MiB more at 10,000 vehicles.

_EMPTY, _DEAD = -1, -2  # markers of the index's key slots and of free rows (keys are >= 0)
# the columns of an encounter's row (float64; the steps and kinds exact as floats)
_START, _LAST, _STEPS, _KIND_LO, _KIND_HI = 0, 1, 2, 3, 4
_AGG = 5  # the extremes (_MIN_COLUMNS, then _MAX_COLUMNS), then PET
_N_AGG = len(_AGG_NAMES) + 1
_PET = _AGG + len(_AGG_NAMES)  # the row column that holds PET (NaN: no touch yet)
_ARG = _AGG + _N_AGG  # first time of each _ARG_COLUMNS minimum, then the angle then
_ROW_WIDTH = _ARG + 2 * len(_ARG_COLUMNS)


@KERNELS.kernel()
def _slot_of(index_keys, key):
    """Where ``key`` sits in the index (True), else the slot it would take (False)."""
    mask = index_keys.shape[0] - 1
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    h ^= h >> np.uint64(32)
    s = np.int64(h & np.uint64(mask))
    free = -1
    while True:
        k = index_keys[s]
        if k == key:
            return s, True
        if k == _EMPTY:
            return (s if free < 0 else free), False
        if k == _DEAD and free < 0:
            free = s
        s = (s + 1) & mask


@KERNELS.kernel()
def _reindex(index_keys, index_rows, capacity):
    """The index's live entries in a fresh index of ``capacity`` slots (a power of two)."""
    new_keys = np.full(capacity, _EMPTY, np.int64)
    new_rows = np.empty(capacity, np.int64)
    for s in range(index_keys.shape[0]):
        if index_keys[s] >= 0:
            d, _ = _slot_of(new_keys, index_keys[s])
            new_keys[d] = index_keys[s]
            new_rows[d] = index_rows[s]
    return new_keys, new_rows


@KERNELS.kernel()
def _room(keys, rows, n):
    """``keys`` and ``rows`` with room for row ``n`` (twice the size when full)."""
    if n < keys.shape[0]:
        return keys, rows
    grown_keys = np.empty(2 * keys.shape[0], np.int64)
    grown_keys[:n] = keys[:n]
    grown_rows = np.empty((2 * keys.shape[0], rows.shape[1]))
    grown_rows[:n] = rows[:n]
    return grown_keys, grown_rows


@KERNELS.kernel(
    "Tuple((int64[:], int64[:], int64, int64[:], float64[:, :], int64[:], int64, int64, "
    "int64[:], float64[:, :], int64))(int64[:], int64[:], int64, int64[:], float64[:, :], "
    "int64[:], int64, int64, "
    "int64[:], int64[:], int64[:], int64[:], float32[:, :], float64[:], int64[:], "
    "float64[:], int64, int64[:], float64, int64[:], float64[:, :])"
)
def _track_steps(index_keys, index_rows, dead, row_keys, rows, free, n_free, n_used,
                 ego, other, ego_kind, other_kind, vals, angle, bounds, times, n_min,
                 arg_cols, gap, closed_keys, closed_rows):  # fmt: skip
    """Fold several steps of pair rows into the open encounters: ``rows`` (their
    columns, ``_START`` ...; rows from ``n_used`` on never used yet), ``row_keys``
    (each row's pair key, ``_DEAD`` for a free row), ``free[:n_free]`` (the free
    rows), found through ``index_keys``/``index_rows`` (a pair's key and its row per
    slot, or a marker; ``dead`` slots marked ``_DEAD``). Step k's pair rows are
    ``bounds[k]:bounds[k + 1]``, any order, both orders of a pair allowed.

    ``vals [columns, rows]``: minima of the first ``n_min`` columns are kept, maxima
    of the rest; an encounter's ``_ARG + k`` is the first time the minimum of column
    ``arg_cols[k]`` was seen, ``_ARG + len(arg_cols) + k`` the ``angle`` of the pair
    row that set it. An encounter seen again after more than ``gap`` closes and a new
    one opens; after the last step those not seen for more than ``gap`` close. The
    closed ones go to ``closed_keys``/``closed_rows``; these and the rows double
    when full (:func:`_room`; row keys past ``n_used`` are never read). Returns
    the state, the closed arrays (new ones where one had to grow) and how many
    closed."""
    n_closed = 0
    n_arg = arg_cols.shape[0]
    for k in range(times.shape[0]):
        t = times[k]
        for p in range(bounds[k], bounds[k + 1]):
            e, o = ego[p], other[p]
            key = (e << 32) | o if e <= o else (o << 32) | e
            s, found = _slot_of(index_keys, key)
            fresh = not found
            if found:
                r = index_rows[s]
                if rows[r, _LAST] != t:  # the pair's first row of this step
                    if t - rows[r, _LAST] > gap:  # seen again, but after a pause: a new one
                        closed_keys, closed_rows = _room(closed_keys, closed_rows, n_closed)
                        closed_keys[n_closed] = key
                        closed_rows[n_closed] = rows[r]
                        n_closed += 1
                        fresh = True
                    else:
                        rows[r, _STEPS] += 1
                        rows[r, _LAST] = t
            else:
                if n_free:
                    n_free -= 1
                    r = free[n_free]
                else:
                    row_keys, rows = _room(row_keys, rows, n_used)
                    if free.shape[0] < rows.shape[0]:  # grown: no row is free now
                        free = np.empty(rows.shape[0], np.int64)
                    r = n_used
                    n_used += 1
                if index_keys[s] == _DEAD:
                    dead -= 1
                index_keys[s] = key
                index_rows[s] = r
                row_keys[r] = key
            if fresh:
                rows[r, _START] = rows[r, _LAST] = t
                rows[r, _STEPS] = 1
                rows[r, _KIND_LO] = ego_kind[p] if e <= o else other_kind[p]
                rows[r, _KIND_HI] = other_kind[p] if e <= o else ego_kind[p]
                for c in range(_AGG, rows.shape[1]):
                    rows[r, c] = np.nan
            for c in range(vals.shape[0]):
                v = vals[c, p]
                cur = rows[r, _AGG + c]
                if c < n_min:
                    if math.isnan(cur) or v < cur:
                        rows[r, _AGG + c] = v
                        if not math.isnan(v):  # a new minimum: remember when, and the angle
                            for a in range(n_arg):
                                if arg_cols[a] == c:
                                    rows[r, _ARG + a] = t
                                    rows[r, _ARG + n_arg + a] = angle[p]
                elif math.isnan(cur) or v > cur:
                    rows[r, _AGG + c] = v
            live = n_used - n_free
            if 2 * (live + dead) > index_keys.shape[0]:  # half full: grow, or drop the dead
                grow = 2 if 4 * live > index_keys.shape[0] else 1
                index_keys, index_rows = _reindex(index_keys, index_rows,
                                                  grow * index_keys.shape[0])  # fmt: skip
                dead = 0
    t = times[times.shape[0] - 1]
    for r in range(n_used):
        if row_keys[r] >= 0 and t - rows[r, _LAST] > gap:
            closed_keys, closed_rows = _room(closed_keys, closed_rows, n_closed)
            closed_keys[n_closed] = row_keys[r]
            closed_rows[n_closed] = rows[r]
            n_closed += 1
            s, _ = _slot_of(index_keys, row_keys[r])
            index_keys[s] = _DEAD
            dead += 1
            row_keys[r] = _DEAD
            free[n_free] = r
            n_free += 1
    if 2 * (n_used - n_free + dead) > index_keys.shape[0]:
        index_keys, index_rows = _reindex(index_keys, index_rows, index_keys.shape[0])
        dead = 0
    return (index_keys, index_rows, dead, row_keys, rows, free, n_free, n_used, closed_keys,
            closed_rows, n_closed)  # fmt: skip


def _steps_of(chunks) -> tuple[np.ndarray, np.ndarray]:
    """The row after each step's last, and each step's time, of chunks (none empty)
    that hold one step each or several consecutive steps (a run's batches)."""
    ends: list[int] = []
    times: list[float] = []
    offset = 0
    for chunk in chunks:
        time = chunk["time"]
        if time[0] != time[-1]:  # several steps: each step's first row
            cut = np.flatnonzero(time[1:] != time[:-1]) + 1
            ends.extend((cut + offset).tolist())
            times.extend(np.asarray(time, np.float64)[np.insert(cut, 0, 0)].tolist())
        else:
            times.append(float(time[0]))
        offset += len(time)
        ends.append(offset)
    return np.array(ends, dtype=np.int64), np.array(times, dtype=np.float64)


def _concat(chunks, name: str, dtype=np.float64) -> np.ndarray:
    """Column ``name`` of several steps' chunks, as one new array of ``dtype``."""
    return np.concatenate([c[name] for c in chunks], dtype=dtype)


def _read_only(chunks, name: str, dtype) -> np.ndarray:
    """:func:`_concat` for a kernel that only reads the column during the call: one
    chunk's own array where it is of ``dtype`` already (a dense step is a row group
    of its own, whose copies were ~10 MB a step at 5,000 vehicles)."""
    if len(chunks) == 1:
        return np.asarray(chunks[0][name], dtype)
    return _concat(chunks, name, dtype)


@dataclass(frozen=True)
class _PointBlock:
    """An agents row group's points as PET reads them, compactly (a 5,000-vehicle city
    holds ~30 s of them): the time once per step, each width as a code into the
    group's few distinct widths; id codes and positions as they are."""

    step_time: np.ndarray  # [steps]
    step_end: np.ndarray  # [steps] the row after each step's last
    code: np.ndarray  # int32 [rows]
    x: np.ndarray
    y: np.ndarray
    width_code: np.ndarray  # [rows] into width_values
    width_values: np.ndarray

    @classmethod
    def of_chunks(cls, chunks) -> _PointBlock:
        widths, width_code = np.unique(_concat(chunks, "width"), return_inverse=True)
        step_end, step_time = _steps_of(chunks)
        return cls(
            step_time=step_time,
            step_end=step_end,
            code=_concat(chunks, "agent_id", np.int32),
            x=_pet_position(_concat(chunks, "x", np.float32)),
            y=_pet_position(_concat(chunks, "y", np.float32)),
            width_code=width_code.astype(np.min_scalar_type(max(widths.size - 1, 0))),
            width_values=widths,
        )

    def between(self, t_from: float, t_to: float) -> _BlockPoints:
        """The points with t_from <= time < t_to (nothing copied until taken)."""
        first, last = np.searchsorted(self.step_time, (t_from, t_to))
        lo = int(self.step_end[first - 1]) if first else 0
        hi = int(self.step_end[last - 1]) if last else 0
        return _BlockPoints(self, lo, hi)


@dataclass(frozen=True)
class _BlockPoints:
    """Rows ``lo:hi`` of a :class:`_PointBlock`, as :func:`_pet_in_strips` takes them:
    the time and width of a row are only made for the rows taken."""

    block: _PointBlock
    lo: int
    hi: int

    @property
    def x(self) -> np.ndarray:
        return self.block.x[self.lo : self.hi]

    def last_time(self) -> float:
        return float(self.block.step_time[np.searchsorted(self.block.step_end, self.hi - 1,
                                                          side="right")])  # fmt: skip

    def take(self, at) -> tuple[np.ndarray, ...]:
        block = self.block
        rows = np.arange(self.lo, self.hi)[at]
        step = np.searchsorted(block.step_end, rows, side="right")
        return (block.step_time[step], block.code[rows], block.x[rows], block.y[rows],
                block.width_values[block.width_code[rows]])  # fmt: skip

    def widest(self) -> float:
        return float(self.block.width_values.max())


@dataclass(eq=False)
class _Encounters:
    """Encounters column-wise and compactly: the closed ones of a tracker call, and at
    the end the open ones. The kernel's rows hold 17 float64 each (144 bytes with the
    key); these 82: the extremes of float32 measures as float32 (exact), the steps and
    kinds as integers, and only the critical step's time and angle, which are final
    once an encounter has closed. A 5,000-vehicle city closes ~4,400 encounters a
    second, all held until the run ends."""

    keys: np.ndarray  # int64: lower code << 32 | higher code
    start: np.ndarray  # float64 [s]
    last: np.ndarray  # float64 [s]
    steps: np.ndarray  # int32
    kinds: np.ndarray  # int8 [n, 2]: the kinds of the lower and of the higher code
    extremes: np.ndarray  # float32 [n, 7]: _MIN_COLUMNS, then _MAX_COLUMNS
    pet: np.ndarray  # float64 [s], NaN: no touch (yet)
    critical: np.ndarray  # float64 [n, 2]: time and conflict angle of the critical step

    @classmethod
    def of_rows(cls, keys: np.ndarray, rows: np.ndarray) -> _Encounters:
        """From the kernel's rows (copies: the rows may be reused). The critical step is
        the first of the minimum 2-D TTC, else (never finite) of the minimum distance."""
        n_arg = len(_ARG_COLUMNS)
        finite = np.isfinite(rows[:, _AGG + _MIN_COLUMNS.index("ttc_2d")])[:, None]
        critical = np.where(finite, rows[:, _ARG : _ARG + 2 * n_arg : n_arg],
                            rows[:, _ARG + 1 : _ARG + 2 * n_arg : n_arg])  # fmt: skip
        return cls(
            keys.copy(), rows[:, _START].copy(), rows[:, _LAST].copy(),
            rows[:, _STEPS].astype(np.int32), rows[:, _KIND_LO : _KIND_HI + 1].astype(np.int8),
            rows[:, _AGG:_PET].astype(np.float32), rows[:, _PET].copy(), critical,
        )  # fmt: skip

    @classmethod
    def concat(cls, parts: list[_Encounters], release: bool) -> _Encounters:
        """One of all ``parts``; with ``release`` each part lets go of a column once it
        is copied (nothing else may hold them then), so they are not held twice."""
        columns = {}
        for name in (f.name for f in dataclass_fields(cls)):
            columns[name] = np.concatenate([getattr(part, name) for part in parts])
            if release:
                for part in parts:
                    setattr(part, name, None)
        return cls(**columns)


class EncounterTracker:
    """Groups the scored pairs into encounters step by step (what ``find_encounters``
    does on a stored pairs table, with the same result; a test holds it to that).

    Per step, one compiled pass folds each pair row into its encounter (both orders
    of a pair fold into one), found in a hash table of the open encounters, or opens
    one; an encounter seen again after more than ``gap_s`` closes and a new one
    opens, and after each call those not seen for more than ``gap_s`` close. Memory
    holds the open encounters and one row per closed one, not the pairs.
    :meth:`update_steps` does the same for many steps at once (the run's Parquet
    sink hands it each row group): one compiled call instead of a few dozen numpy
    calls per step.

    The run's sink also hands it the agents' positions (:meth:`add_points`) and,
    with each step's pairs, their conflict angles. Then PET and the conflict angle
    are found as the run goes, so the end of a run reads nothing back:

    - the conflict angle at the critical step is kept with the time of the
      minimum that sets it (the first step of the minimum 2-D TTC, else of the
      minimum distance), as ``conflict_types`` reads it from stored agents;
    - PET is computed in time slabs of :data:`PET_SLAB_S` (the compiled pass of
      ``post_encroachment_times``), each once it can no longer change: all its
      points and their partners of the ``pet_max_s`` before are in, and the pairs
      have been grouped up to ``pet_max_s`` past the slab, so every encounter
      whose window holds one of its touches has begun (an encounter still open
      then has ended less than ``gap_s`` ago, and its window holds them already).
      Points older than the next slab's partners are dropped, so memory holds
      about ``PET_SLAB_S + 2 * pet_max_s`` of positions, not the run.
    """

    _N_MIN = len(_MIN_COLUMNS)
    _ARG_COLS = np.array([_MIN_COLUMNS.index(c) for c in _ARG_COLUMNS], np.int64)
    _FIRST_SLOTS = 1024  # the index doubles whenever it is half full, the rows when full
    # a pair's key is lower code << 32 | higher code: the PET kernel's a * n_agents + b
    _KEY_BASE = np.int64(1 << 32)

    def __init__(self, step_length: float, params: EncounterParams | None = None) -> None:
        self.params = params or EncounterParams()
        self._gap = self.params.gap_s + 0.5 * step_length
        self._clear()

    def _clear(self) -> None:
        # the open encounters: rows (_START ...; those from _used on not used yet), each
        # row's pair key (lower code << 32 | higher code; _DEAD for a free row), the free
        # rows (a stack of _n_free), and the hash index: a key or marker per slot and
        # the row it points to
        self._rows = np.empty((self._FIRST_SLOTS // 2, _ROW_WIDTH))
        self._row_keys = np.full(self._FIRST_SLOTS // 2, _DEAD, np.int64)
        self._free = np.empty(self._FIRST_SLOTS // 2, np.int64)
        self._n_free = self._used = 0
        self._index_keys = np.full(self._FIRST_SLOTS, _EMPTY, np.int64)
        self._index_rows = np.empty(self._FIRST_SLOTS, np.int64)
        self._dead = 0  # index slots marked _DEAD
        self._closed_room = 1024  # the room the next call starts with for closing rows
        self._closed: list[_Encounters] = []  # those closed, one part per call
        self._closed_end: list[float] = []  # the latest end time in each closed part
        # PET as the run goes: the points of each agents group not yet behind every slab
        # to come (_PointBlock), and how far the inputs have come
        self._points: list[_PointBlock] = []
        self._points_until = -np.inf  # every point up to this time is in
        self._pairs_until = -np.inf  # the pairs are grouped up to this time
        self._pet_from: float | None = None  # start of the next slab (None: no points yet)
        self._live_closed = 0  # closed parts before this one end too early for any slab

    def update(self, time: float, ego, other, ego_kind, other_kind, measures) -> None:
        """One step: id codes and kinds of the pairs (any order, both orders allowed)
        and their measure columns (a missing measure counts as NaN); the one-step case
        of :meth:`update_steps`."""
        rows = len(ego)
        self.update_steps([{
            **measures, "time": np.full(rows, float(time)), "ego_id": ego, "other_id": other,
            "ego_kind": ego_kind, "other_kind": other_kind,
        }])  # fmt: skip

    def update_steps(self, chunks) -> None:
        """Several steps in order, each a dict of ``time`` and the :meth:`update`
        arguments as columns (``ego_id``, ``other_id``, ``ego_kind``, ``other_kind``
        and the measures); optionally ``_angle``, each row's conflict angle
        (:func:`conflict_angles_deg` of its two headings). A step without
        rows is skipped: an encounter it would have closed closes at the pair's next
        rows or stays in the result as it is, the same encounter either way."""
        chunks = [c for c in chunks if len(c["time"])]
        if not chunks:
            return
        ends, times = _steps_of(chunks)
        bounds = np.zeros(ends.size + 1, np.int64)
        bounds[1:] = ends
        rows = int(bounds[-1])
        columns = (*_MIN_COLUMNS, *_MAX_COLUMNS)
        vals = np.empty((len(columns), rows), np.float32)  # filled in place: no stack
        for k, column in enumerate(columns):
            if column in chunks[0]:
                np.concatenate([c[column] for c in chunks], out=vals[k], casting="same_kind")
            else:
                vals[k] = np.nan
        if all("_angle" in c for c in chunks):
            angle = _read_only(chunks, "_angle", np.float64)
        else:
            angle = np.full(rows, np.nan)
        # room for as many closed encounters as the last call had (the kernel doubles it
        # when more close): room for every open one and every row, the bound, was 26 MB
        # a step at 5,000 vehicles, and held the heap's pages of it
        room = self._closed_room
        (self._index_keys, self._index_rows, self._dead, self._row_keys, self._rows,
         self._free, self._n_free, self._used, closed_keys, closed_rows,
         n_closed) = _track_steps(
            self._index_keys, self._index_rows, self._dead, self._row_keys, self._rows,
            self._free, self._n_free, self._used,
            _read_only(chunks, "ego_id", np.int64), _read_only(chunks, "other_id", np.int64),
            _read_only(chunks, "ego_kind", np.int64),
            _read_only(chunks, "other_kind", np.int64),
            vals, angle, bounds, times, self._N_MIN, self._ARG_COLS, self._gap,
            np.empty(room, np.int64), np.empty((room, _ROW_WIDTH)))  # fmt: skip
        self._closed_room = max(1024, 2 * n_closed)
        if n_closed:
            part = _Encounters.of_rows(closed_keys[:n_closed], closed_rows[:n_closed])
            self._closed.append(part)
            self._closed_end.append(float(part.last.max()))
        self._pairs_until = float(times[-1])
        self._pet_ready_slabs()

    def _open(self) -> tuple[np.ndarray, np.ndarray]:
        """The open encounters' keys and rows (copies, in row order)."""
        live = self._row_keys[: self._used] >= 0
        return self._row_keys[: self._used][live], self._rows[: self._used][live]

    # -- PET as the run goes ----------------------------------------------------------

    def add_points(self, chunks) -> None:
        """Several steps of agents in order, each a dict of ``time``, ``agent_id``
        (codes), ``x``, ``y`` and ``width`` columns (an agents row group's chunks)."""
        chunks = [c for c in chunks if len(c["time"])]
        if not chunks:
            return
        block = _PointBlock.of_chunks(chunks)
        self._points.append(block)
        self._points_until = float(block.step_time[-1])
        if self._pet_from is None:
            self._pet_from = float(block.step_time[0])
        self._pet_ready_slabs()

    def _pet_ready_slabs(self) -> None:
        pet_max = self.params.pet_max_s
        while self._pet_from is not None:
            t_to = self._pet_from + PET_SLAB_S
            if self._points_until < t_to or self._pairs_until < t_to + pet_max:
                return
            self._pet_of_slab(self._pet_from, t_to)
            self._pet_from = t_to

    @property
    def pet_until(self) -> float:
        """PET is final for every touch before this time (-inf: none yet)."""
        return -np.inf if self._pet_from is None else self._pet_from

    def finish_pet(self) -> None:
        """The slabs left once every step is in (the end of the run)."""
        while self._pet_from is not None and self._pet_from <= self._points_until:
            self._pet_of_slab(self._pet_from, self._pet_from + PET_SLAB_S)
            self._pet_from += PET_SLAB_S
        self._points = []

    def _pet_of_slab(self, t_from: float, t_to: float) -> None:
        """PET of the touches whose later point lies in [t_from, t_to), into the
        encounters (open and closed) whose window can hold them."""
        pet_max = self.params.pet_max_s
        partners_from = t_from - pet_max - 1e-9
        while self._points and self._points[0].step_time[-1] < partners_from:
            self._points.pop(0)  # behind this slab's partners, so behind every later slab's
        pieces = [block.between(partners_from, t_to) for block in self._points]
        pieces = [piece for piece in pieces if piece.hi > piece.lo]
        if not pieces or pieces[-1].last_time() < t_from:  # no point of its own
            return
        # the encounters a touch of this slab can belong to: ended at most 2 pet_max
        # before it (a touch's earlier point is at most pet_max before the slab)
        ended_from = t_from - 2 * pet_max
        while (self._live_closed < len(self._closed)
               and self._closed_end[self._live_closed] < ended_from):  # fmt: skip
            self._live_closed += 1
        # (keys, start, end, PET) of the closed parts that may still be touched, then of
        # the open rows (whose PET column is written in place)
        rows = self._rows[: self._used]
        parts = [(part.keys, part.start, part.last, part.pet)
                 for part in self._closed[self._live_closed :]]  # fmt: skip
        parts.append((self._row_keys[: self._used], rows[:, _START], rows[:, _LAST], None))
        # a free row is not an encounter's (its times may be anything)
        chosen = [np.flatnonzero((keys >= 0) & (last >= ended_from))
                  for keys, _, last, _ in parts]  # fmt: skip
        keys = np.concatenate([part[0][at] for part, at in zip(parts, chosen, strict=True)])
        if keys.size == 0:
            return
        starts, ends = (
            np.concatenate([part[col][at] for part, at in zip(parts, chosen, strict=True)])
            for col in (1, 2)
        )  # fmt: skip
        order = np.argsort(keys, kind="stable")
        pet = np.full(keys.size, np.inf)
        _pet_in_strips(pieces, float(t_from), self._KEY_BASE, keys[order],
                       starts[order], ends[order], float(pet_max), pet)  # fmt: skip
        found = np.full(keys.size, np.inf)
        found[order] = pet
        offset = 0
        for (*_, pet_of), at in zip(parts, chosen, strict=True):
            mine = found[offset : offset + at.size]
            offset += at.size
            hit = np.isfinite(mine)
            if not hit.any():
                continue
            if pet_of is None:  # the open rows
                rows[at[hit], _PET] = np.fmin(rows[at[hit], _PET], mine[hit])
            else:
                pet_of[at[hit]] = np.fmin(pet_of[at[hit]], mine[hit])

    def result(self, vocabulary: np.ndarray, *, release: bool = False) -> dict[str, np.ndarray]:
        """All encounters, the columns ``find_encounters`` returns, ``vocabulary``
        holding the id of every code: ``agent_a`` < ``agent_b`` as strings, encounter
        ids in the order of (agent_a, agent_b, start_time); ``_a``/``_b`` are the
        codes. The ids and kinds are object arrays of the vocabulary's strings (not
        copies of them), the measures float32 as stored. ``pet`` (NaN where none, or
        where no points were given) and ``_critical_angle`` (NaN without headings)
        are what was found as the run went (call :meth:`finish_pet` first). With
        ``release`` the tracker gives up its encounters as it builds the result (the
        run's path, once at its end: a dense city holds hundreds of thousands)."""
        (whole,) = self.result_slices(vocabulary, release=release)
        return whole

    def result_slices(
        self, vocabulary: np.ndarray, *, release: bool = False, rows: int | None = None
    ) -> Iterator[dict[str, np.ndarray]]:
        """:meth:`result`'s columns, ``rows`` encounters at a time in encounter-id order
        (None: all in one), so that a dense run's table need not be built whole: its
        columns for 264,000 encounters (a 5,000-vehicle city's minute) are ~40 MB.
        Nothing is done until the first slice is asked for; at least one slice comes,
        empty where there are no encounters."""
        parts = [*self._closed, _Encounters.of_rows(*self._open())]
        if release:
            self._clear()
        found = _Encounters.concat(parts, release)
        del parts
        kinds = found.kinds.astype(np.int64)
        lo, hi = found.keys >> 32, found.keys & 0xFFFFFFFF
        found.keys = None
        vocabulary = np.asarray(vocabulary, dtype=object)
        # each id's place in string order: compared and sorted as integers
        rank = np.empty(len(vocabulary), np.int64)
        rank[np.argsort(vocabulary.astype(str), kind="stable")] = np.arange(len(vocabulary))
        swap = rank[lo] > rank[hi]
        a, b = np.where(swap, hi, lo), np.where(swap, lo, hi)
        kind_a = np.where(swap, kinds[:, 1], kinds[:, 0])
        kind_b = np.where(swap, kinds[:, 0], kinds[:, 1])
        del lo, hi, swap, kinds
        order = np.lexsort((found.start, rank[b], rank[a]))
        labels = np.array(KIND_LABELS, dtype=object)
        extremes = (*_MIN_COLUMNS, *_MAX_COLUMNS)
        n = order.size
        step = n if rows is None else max(int(rows), 1)
        for first in range(0, n, step) if n else (0,):
            at = order[first : first + step]
            yield {
                "encounter_id": np.arange(first, first + at.size, dtype=np.int32),
                "agent_a": vocabulary[a[at]],
                "agent_b": vocabulary[b[at]],
                "kind_a": labels[kind_a[at]],
                "kind_b": labels[kind_b[at]],
                "start_time": found.start[at],
                "end_time": found.last[at],
                "steps": found.steps[at],
                **{_AGG_NAMES[c]: found.extremes[at, k] for k, c in enumerate(extremes)},
                "pet": found.pet[at],
                "_a": a[at],
                "_b": b[at],
                "_critical_time": found.critical[at, 0],
                "_critical_angle": found.critical[at, 1],
            }


# Rows converted to Arrow and written at a time at the end of a run (one row group
# each): with 131,072 the 5,000-vehicle city's write raised its peak by ~16 MiB at
# the end; with 32,768 the peak stays where the stepping put it.
_ENCOUNTER_GROUP_ROWS = 1 << 15


def _write_table(root: Path, scenario: str, run_id: str, encounters: Columns | pd.DataFrame) -> int:
    """Write the encounters as one part file (see :func:`_write_slices`)."""
    return _write_slices(root, scenario, run_id, [encounters])


def _write_slices(root: Path, scenario: str, run_id: str, slices: Iterable) -> int:
    """Write the encounters, given as consecutive slices of rows (each columns or a
    DataFrame), as one part file, converting at most ``_ENCOUNTER_GROUP_ROWS`` rows
    at a time (a dense run's table would otherwise be held twice, as numpy and as
    Arrow); how many rows."""
    folder = partition_dir(root, "encounters", scenario, run_id)
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / "part-00000.parquet"
    tmp = temporary_path(final)
    total = 0
    with pq.ParquetWriter(tmp, ENCOUNTERS_SCHEMA, compression="zstd") as writer:
        for encounters in slices:
            columns = {f.name: np.asarray(encounters[f.name]) for f in ENCOUNTERS_SCHEMA}
            rows = _rows(encounters)
            for lo in range(0, rows, _ENCOUNTER_GROUP_ROWS):
                part = slice(lo, lo + _ENCOUNTER_GROUP_ROWS)
                # NaN is stored as null, as pandas' conversion does (from_pandas)
                writer.write_table(pa.Table.from_arrays(
                    [pa.array(columns[f.name][part], type=f.type, from_pandas=True)
                     for f in ENCOUNTERS_SCHEMA],
                    schema=ENCOUNTERS_SCHEMA,
                ))  # fmt: skip
                pa.default_memory_pool().release_unused()
            total += rows
            del columns, encounters
    os.replace(tmp, final)
    return total


_AGENT_COLUMNS = ["time", "agent_id", "x", "y", "width", "heading"]


def write_tracked_encounters(
    root: str | Path, scenario: str, run_id: str, tracker: EncounterTracker, vocabulary
) -> int:
    """The run-time path: the tracker's encounters, with the PET and conflict angles it
    found as the run went (nothing is read back)."""
    tracker.finish_pet()
    slices = tracker.result_slices(
        np.asarray(vocabulary, dtype=object), release=True, rows=_ENCOUNTER_GROUP_ROWS
    )
    return _write_slices(Path(root), scenario, run_id, map(_with_conflict_type, slices))


def _with_conflict_type(encounters: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    encounters["conflict_type"] = classify_conflict_angles(encounters["_critical_angle"])
    return encounters


def write_encounters(
    root: str | Path,
    scenario: str,
    run_id: str,
    step_length: float,
    params: EncounterParams | None = None,
) -> int:
    """Recompute a stored run's encounters from its pairs and agents (the reference
    path: KD-tree PET); return how many."""
    p = params or EncounterParams()
    root = Path(root)
    pairs = _read(root, "pairs", scenario, run_id, _PAIR_COLUMNS)
    agents = _read(root, "agents", scenario, run_id, _AGENT_COLUMNS)
    vocabulary = _words(agents.column("agent_id")) if agents.num_rows else np.array([], str)
    encounters = find_encounters(pairs, vocabulary, step_length, p)
    encounters["pet"] = post_encroachment_times_reference(agents, vocabulary, encounters, p)
    encounters["conflict_type"] = conflict_types(agents, vocabulary, encounters)
    return _write_table(root, scenario, run_id, encounters)


KERNELS.bind(globals())
