"""Sinks receive every step of a run. The Parquet sink is the durable record.

Layout under the dataset root (hive partitions)::

    ROOT/agents/scenario=S/run=R/part-00000.parquet
    ROOT/pairs/scenario=S/run=R/part-00000.parquet
    ROOT/collisions/scenario=S/run=R/part-00000.parquet

Crash safety: a part file is written as ``.part-K.parquet.tmp`` and renamed
to ``part-K.parquet`` only once its footer is written. Readers skip
dot-prefixed files (pyarrow.dataset) and ``*.tmp`` (DuckDB's and polars'
``**/*.parquet`` globs), so a run killed with SIGKILL leaves a dataset that
reads back, missing at most the part being written. Steps are buffered and
written as one row group per flush (few, large row groups; zstd), on a
background thread (:class:`BackgroundWriter`) so that writing overlaps
stepping.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bridge.store.encounters import (
    EncounterTracker,
    pair_conflict_angles_deg,
    write_tracked_encounters,
)
from bridge.store.layout import (
    DEFAULT_FLUSH_STEPS,
    partition_dir,
    temporary_path,
    write_parquet_atomic,
)
from bridge.store.tables import (
    AGENTS_SCHEMA,
    COLLISIONS_SCHEMA,
    KIND_DICTIONARY,
    Vocabulary,
    build_table,
    coded_agents_columns,
    collisions_columns,
    pairs_columns,
    pairs_schema,
    statistics_columns,
)
from risknet.frame import PairScores, ScoredSteps
from risknet.measures import COLUMNS

if TYPE_CHECKING:
    from bridge.sim.session import StepState

TABLES = ("agents", "pairs", "collisions")


class Sink(Protocol):
    """Receives every step of a run, in order.

    A sink may also have ``write_steps(states, batch)``: several consecutive steps
    scored in one engine call (a :class:`~risknet.frame.ScoredSteps`), as the run
    hands them over at small scenes (``bridge.sim.finisher``). A sink without it
    gets each step's own scores through ``write``."""

    def write(self, state: StepState, scores: PairScores) -> None: ...
    def close(self, status: str) -> None: ...


def close_all(closers, status: str) -> Exception | None:
    """Close every hook or sink in ``closers`` with ``status``, even when one fails (a
    full disk): the ones after a failure hear "failed", so a subscriber is not told
    "completed" of a run whose row will say failed. The first failure, or None."""
    failure = None
    for closer in closers:
        try:
            closer.close(status if failure is None else "failed")
        except Exception as exc:
            failure = failure or exc
    return failure


def failure_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def close_run(
    closers, parquet: ParquetSink, status: str, error: str | None
) -> tuple[str, str | None, int | None, Exception | None]:
    """A run's (or replay's) wrap-up: every hook and sink closed even when one fails (a
    full disk), then, for a completed run, the encounters table. Returns the run's
    status and error afterwards, the encounters written (None if not), and the failure
    to raise once the row is written: only when the run had completed, since otherwise
    its own error is on its way out (the failure is added to that error's text)."""
    completed = status == "completed"
    failure = close_all(closers, status)
    encounters = None
    if completed and failure is None:
        try:  # PET needs whole trajectories: computed once the run's agents are on disk.
            encounters = parquet.write_encounters()
        except Exception as exc:
            failure = exc
    if failure is None:
        return status, error, encounters, None
    if completed:
        return "failed", failure_text(failure), None, failure
    return status, f"{error}; then, closing: {failure_text(failure)}", None, None


class BackgroundWriter:
    """One thread that runs a sink's Parquet work (Arrow conversion, compression, renames).

    pyarrow releases the GIL while it converts and compresses, so on a
    machine with a second core the writing overlaps SUMO's stepping instead of
    adding to it. Tasks run in submission order. Each task belongs to a ``lane``
    (a table), and a lane has at most one task in the writer's hands: submitting
    its next one first waits until the previous one has run (back-pressure:
    nothing is dropped). The first error is raised again in the stepping thread
    at the next submit or at ``drain``.

    One task per lane is enough: the writer finishes a row group before the next one
    of its table fills (every 100-200 steps at the default scenes, every step of a
    5,000-vehicle city, whose SUMO step is far longer than the write), and each
    group waiting holds its buffers: two tasks waiting in all, of any tables,
    raised the default city's peak by 8-12 MiB (docs/performance.md, "Encounters
    found as the run goes"). Lanes keep the tables apart: with one task in all, an
    agents group that closed while the writer was busy with a pairs group (~20 ms
    at the default intersection) held the stepping thread until that write was done.
    """

    def __init__(self) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="parquet")
        self._pending: list = []  # (lane, future), in submission order

    def submit(self, fn, *args, lane=None) -> None:
        # One thread runs the tasks in order: once a lane's task is done, so is
        # every task before it, and waiting for it re-raises the first failure.
        waited = next((i for i, (other, _) in enumerate(self._pending) if other == lane), -1)
        self._reap(upto=waited)
        self._pending.append((lane, self._pool.submit(fn, *args)))

    def _reap(self, upto: int = -1) -> None:
        """Collect the finished tasks at the head, waiting for the first ``upto + 1``."""
        while self._pending and (upto >= 0 or self._pending[0][1].done()):
            self._pending.pop(0)[1].result()  # re-raises a failed write here
            upto -= 1

    def drain(self) -> None:
        self._reap(upto=len(self._pending) - 1)

    def shutdown(self) -> None:
        try:
            self.drain()
        finally:
            self._pool.shutdown(wait=True)


class _Inline:
    """The same interface, running each task at once (for a writer used on its own)."""

    def submit(self, fn, *args, lane=None) -> None:
        fn(*args)

    def drain(self) -> None:
        pass

    def shutdown(self) -> None:
        pass


class PartWriter:
    """Buffered writer of one table's part files in one partition folder.

    ``append`` only buffers numpy columns; every ``flush_steps`` steps (or
    ``flush_rows`` rows) the buffer becomes one row group, converted and
    written by ``executor`` (a :class:`BackgroundWriter`, or inline).
    ``on_group(chunks)``, if given, sees each group's per-step chunks first, on
    the same thread (in step order); ``after_group(steps)`` runs once the group is
    written (the run gives freed memory back there).

    A row group closes once it holds ``flush_rows`` rows (or one step that holds
    more): 65,536 keeps the buffers of a group, its Arrow copy and the group waiting
    for the writer to a few MB at the default scenes. Against 100,000 it lowered the
    peak of a 300 s run by 10 MiB on the highway, 8 on the intersection and 13 on the
    city, at the same speed; with 250,000 a 380-vehicle highway run peaked about 25
    MiB higher than with 100,000 (docs/performance.md, "A run's memory").
    """

    def __init__(
        self,
        folder: Path,
        schema: pa.Schema,
        *,
        flush_rows: int = 65_536,
        flush_steps: int = DEFAULT_FLUSH_STEPS,
        row_groups_per_part: int = 4,
        dictionaries: Callable[[], dict[str, pa.Array]] | None = None,
        executor: BackgroundWriter | _Inline | None = None,
        on_group: Callable[[list[dict[str, np.ndarray]]], None] | None = None,
        after_group: Callable[[int], None] | None = None,
    ) -> None:
        self.folder = folder
        self.on_group = on_group
        self.after_group = after_group
        self.schema = schema
        self.dictionaries = dictionaries or dict
        self.executor = executor or _Inline()
        self.flush_rows = flush_rows
        self.flush_steps = flush_steps
        self.row_groups_per_part = row_groups_per_part
        # Parquet's own dictionary encoding only where values repeat (ids,
        # kinds, lanes): trying it on every float column costs more than the
        # compression itself and makes the files larger.
        self._dictionary_columns = [f.name for f in schema if pa.types.is_dictionary(f.type)]
        self._statistics_columns = statistics_columns(schema)
        self._buffer: list[dict[str, np.ndarray]] = []
        self._buffered_rows = 0
        self._buffered_steps = 0
        self._writer: pq.ParquetWriter | None = None
        self._part = 0
        self._groups_in_part = 0
        self.rows_written = 0
        self.files: list[Path] = []
        self._close_submitted = False

    def _paths(self) -> tuple[Path, Path]:
        name = f"part-{self._part:05d}.parquet"
        final = self.folder / name
        return temporary_path(final), final

    def append(self, columns: dict[str, np.ndarray], bounds: np.ndarray | None = None) -> None:
        """Buffer one step's columns (numpy); Arrow conversion happens per flush.

        ``bounds`` (``[K + 1]`` row bounds): the columns hold K consecutive steps.
        They are cut where a step at a time would have closed a row group, so the
        groups are the same however the steps came."""
        if bounds is None:
            self._add(columns, 1, len(columns["step"]))
            return
        steps, lo = len(bounds) - 1, 0
        while lo < steps:
            rows = self._buffered_rows + (bounds[lo + 1 :] - bounds[lo])
            taken = self._buffered_steps + np.arange(1, steps - lo + 1)
            full = np.flatnonzero((rows >= self.flush_rows) | (taken >= self.flush_steps))
            hi = steps if full.size == 0 else lo + int(full[0]) + 1
            if lo == 0 and hi == steps:
                part = columns
            else:
                a, b = int(bounds[lo] - bounds[0]), int(bounds[hi] - bounds[0])
                part = {name: values[a:b] for name, values in columns.items()}
            self._add(part, hi - lo, int(bounds[hi] - bounds[lo]))
            lo = hi

    def _add(self, columns: dict[str, np.ndarray], steps: int, rows: int) -> None:
        self._buffer.append(columns)
        self._buffered_rows += rows
        self._buffered_steps += steps
        if self._buffered_rows >= self.flush_rows or self._buffered_steps >= self.flush_steps:
            self.flush()

    def flush(self) -> None:
        if not self._buffer:
            return
        chunks, steps = self._buffer, self._buffered_steps
        # The dictionaries are snapshotted here: the vocabularies keep growing. The
        # buffer is emptied once the group is handed over: a submit that raises
        # another table's failure leaves it here for the next flush.
        self.executor.submit(self._write_group, chunks, steps, self.dictionaries(), lane=self)
        self._buffer, self._buffered_rows, self._buffered_steps = [], 0, 0

    def _write_group(self, chunks, steps: int, dictionaries) -> None:
        if self.on_group is not None:
            self.on_group(chunks)
        table = build_table(chunks, self.schema, dictionaries, consume=True, compact=True)
        if table.num_rows == 0:
            return
        if self._writer is None:
            self.folder.mkdir(parents=True, exist_ok=True)
            tmp, _ = self._paths()
            self._writer = pq.ParquetWriter(
                tmp,
                self.schema,
                compression="zstd",
                use_dictionary=self._dictionary_columns,
                write_statistics=self._statistics_columns,
            )
        self._writer.write_table(table, row_group_size=table.num_rows)
        self.rows_written += table.num_rows
        self._groups_in_part += 1
        if self._groups_in_part >= self.row_groups_per_part:
            self._finish_part()
        del table  # its buffers (some are numpy's, zero-copy) are free to give back now
        if self.after_group is not None:
            self.after_group(steps)

    def _finish_part(self) -> None:
        if self._writer is None:
            return
        self._writer.close()
        self._writer = None
        tmp, final = self._paths()
        os.replace(tmp, final)
        self.files.append(final)
        self._part += 1
        self._groups_in_part = 0

    def _close_now(self) -> None:
        self._finish_part()
        if not self.files:
            # An empty part keeps the schema visible to readers of this run.
            self.folder.mkdir(parents=True, exist_ok=True)
            final = self._paths()[1]
            write_parquet_atomic(self.schema.empty_table(), final)
            self.files.append(final)

    def close(self) -> None:
        """Write what is buffered and finish the part. Safe to call again after it
        raised (a failure of any table's earlier write): nothing is written twice."""
        self.flush()
        if not self._close_submitted:
            self.executor.submit(self._close_now, lane=self)
            self._close_submitted = True
        self.executor.drain()


#: tries of a table's close: more than the failures the writer can hold (one task per
#: table waits at a time, plus its close)
_CLOSE_TRIES = 2 * len(TABLES) + 2


@dataclass(frozen=True)
class PairAgents:
    """A pairs chunk's columns that come from its rows' two agents (``ego_id``,
    ``other_id``, ``ego_kind``, ``other_kind``, and ``_angle``, the conflict angle the
    encounters read), not gathered yet: each row's agents (``i``, ``j``, rows of the
    batch's agents) and those agents' id codes, kinds and headings.

    The Parquet writer's thread gathers them (:func:`gather_pair_agents`) instead of
    the stepping thread, where the four gathers and the angles were a tenth of a
    default intersection step's finishing. Buffered, a row holds two int32 instead of
    four and a float64; the agents' arrays are a batch's, far fewer than its pairs.
    A chunk cut in two (a row group full in the middle of a batch) cuts the rows."""

    KEY = "_pair_agents"

    i: np.ndarray  # int32 [P]
    j: np.ndarray  # int32 [P]
    codes: np.ndarray  # int32 [N] the agents' id codes
    kind: np.ndarray  # int32 [N]
    heading: np.ndarray  # float64 [N]

    def __len__(self) -> int:
        return len(self.i)

    def __getitem__(self, rows: slice) -> PairAgents:
        return replace(self, i=self.i[rows], j=self.j[rows])


def gather_pair_agents(chunks: list[dict]) -> None:
    """Replace each chunk's :class:`PairAgents` by the columns it stands for (in place,
    on the writer's thread: the chunks are the writer's once handed over)."""
    for chunk in chunks:
        rows = chunk.pop(PairAgents.KEY, None)
        if rows is None:
            continue
        chunk["ego_id"] = rows.codes[rows.i]
        chunk["other_id"] = rows.codes[rows.j]
        chunk["ego_kind"] = rows.kind[rows.i]
        chunk["other_kind"] = rows.kind[rows.j]
        chunk["_angle"] = pair_conflict_angles_deg(rows.i, rows.j, rows.heading)


class ParquetSink:
    """Writes agents, pairs and collisions of one run into the dataset root."""

    def __init__(
        self,
        root: str | Path,
        scenario: str,
        run_id: str,
        step_length: float,
        flush_steps: int = DEFAULT_FLUSH_STEPS,
        after_group: Callable[[int], None] | None = None,
    ) -> None:
        """``after_group(steps)``: called on the writer's thread after each row group."""
        self.root = Path(root)
        self.scenario, self.run_id = scenario, run_id
        # The encounters are grouped, and their PET found, as the pairs and agents go by
        # (no read-back), on the writer's thread, from the chunks the tables get.
        self.encounters = EncounterTracker(step_length)
        measure_columns = list(COLUMNS)
        schemas = {
            "agents": AGENTS_SCHEMA,
            "pairs": pairs_schema(measure_columns),
            "collisions": COLLISIONS_SCHEMA,
        }
        for table in TABLES:
            if partition_dir(self.root, table, scenario, run_id).exists():
                raise FileExistsError(f"run {run_id} already has data under {self.root / table}")
        self._ids, self._lanes = Vocabulary(), Vocabulary()
        self._executor = BackgroundWriter()
        coded = {
            "agents": lambda: {
                "agent_id": self._ids.dictionary(),
                "leader_id": self._ids.dictionary(),
                "kind": KIND_DICTIONARY,
                "lane": self._lanes.dictionary(),
            },
            "pairs": lambda: {
                "ego_id": self._ids.dictionary(),
                "other_id": self._ids.dictionary(),
                "ego_kind": KIND_DICTIONARY,
                "other_kind": KIND_DICTIONARY,
            },
            "collisions": dict,
        }
        self.writers = {
            table: PartWriter(
                partition_dir(self.root, table, scenario, run_id),
                schema,
                dictionaries=coded[table],
                executor=self._executor,
                on_group={
                    "pairs": self._pairs_group,
                    "agents": self.encounters.add_points,
                }.get(table),
                after_group=after_group,
                flush_steps=flush_steps,
            )
            for table, schema in schemas.items()
        }
        self._closed = False

    def _pairs_group(self, chunks: list[dict]) -> None:
        gather_pair_agents(chunks)  # the writer's thread: the ids, kinds and angles first
        self.encounters.update_steps(chunks)

    def write(self, state: StepState, scores: PairScores) -> None:
        self.write_steps((state,), ScoredSteps.of_one(scores))

    def write_steps(self, states: Sequence[StepState], batch: ScoredSteps) -> None:
        """Several consecutive steps scored together: coded once for all of them."""
        scores = batch.scores
        agent_rows = pair_rows = agent_bounds = pair_bounds = None
        if len(batch) > 1:
            steps, times = batch.steps, batch.times
            agent_rows = (batch.per_row(steps), batch.per_row(times))
            pair_rows = (batch.per_row(steps, "pairs"), batch.per_row(times, "pairs"))
            agent_bounds, pair_bounds = batch.agent_bounds, batch.pair_bounds
        agents, id_codes = coded_agents_columns(scores, self._ids, self._lanes, agent_rows)
        # the agents' int32 kinds as coded for their table (both only read them); taken
        # before the append, which may hand the dict to the writer's thread
        pair_agents = PairAgents(scores.pairs.i, scores.pairs.j, id_codes, agents["kind"],
                                 scores.frame.heading)  # fmt: skip
        self.writers["agents"].append(agents, agent_bounds)
        pairs = pairs_columns(scores, strings=False, rows=pair_rows)
        pairs[PairAgents.KEY] = pair_agents
        self.writers["pairs"].append(pairs, pair_bounds)
        for state in states:
            if state.collisions:
                self.writers["collisions"].append(collisions_columns(state.collisions))

    def write_encounters(self) -> int:
        """After ``close``: the run's encounters table (PET and the conflict types found
        as the run went)."""
        return write_tracked_encounters(
            self.root, self.scenario, self.run_id, self.encounters, self._ids.words()
        )

    def close(self, status: str = "completed") -> None:
        if self._closed:
            return
        self._closed = True
        # Every table gets its last rows and its part renamed even if another's write
        # failed (the writer re-raises a failure at the next drain, of any table); the
        # first failure is raised once all are closed.
        failure = None
        for writer in self.writers.values():
            # A failure raised here may be another table's, collected at this table's
            # submit or drain: each one is raised once, so trying again goes on.
            for _ in range(_CLOSE_TRIES):
                try:
                    writer.close()
                    break
                except Exception as exc:
                    failure = failure or exc
        try:
            self._executor.shutdown()
        except Exception as exc:
            failure = failure or exc
        if failure is not None:
            raise failure
