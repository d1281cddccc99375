"""Row groups of a part file: at most ``flush_rows`` rows, ``after_group(steps)`` after each."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bridge.store.sinks import PartWriter


def test_row_groups_are_cut_at_flush_rows_and_each_is_followed_by_after_group(tmp_path):
    schema = pa.schema([("step", pa.int32()), ("value", pa.float32())])
    written = []
    writer = PartWriter(
        tmp_path / "t", schema, flush_rows=10, flush_steps=1000, row_groups_per_part=8,
        after_group=lambda steps: written.append((writer.rows_written, steps)),
    )  # fmt: skip
    for step in range(7):  # 5 rows a step: groups after 10, 20, 30 rows, then 5 at close
        writer.append({"step": np.full(5, step, np.int32),
                       "value": np.arange(5, dtype=np.float32)})  # fmt: skip
    writer.close()
    assert written == [(10, 2), (20, 2), (30, 2), (35, 1)]  # rows so far, the group's steps
    (part,) = writer.files
    meta = pq.ParquetFile(part).metadata
    assert [meta.row_group(k).num_rows for k in range(meta.num_row_groups)] == [10, 10, 10, 5]
    assert pq.read_table(part).column("step").to_pylist() == [s for s in range(7) for _ in range(5)]


def _groups(tmp_path, name, appends, **limits):
    """Row groups (rows, steps) and the steps read back, from ``appends`` of (columns,
    bounds) with ``limits``."""
    schema = pa.schema([("step", pa.int32()), ("value", pa.float32())])
    seen = []
    writer = PartWriter(
        tmp_path / name, schema, row_groups_per_part=100,
        after_group=lambda steps: seen.append((writer.rows_written, steps)), **limits,
    )  # fmt: skip
    for columns, bounds in appends:
        writer.append(columns, bounds)
    writer.close()
    (part,) = writer.files
    return seen, pq.read_table(part).column("step").to_pylist()


def test_steps_appended_together_make_the_same_row_groups_as_one_at_a_time(tmp_path):
    rng = np.random.default_rng(8)
    rows = rng.integers(0, 9, 60)  # rows a step, some steps without any
    values = [rng.random(n).astype(np.float32) for n in rows]

    def steps():  # fresh columns each time: a writer takes its chunks' columns
        return [{"step": np.full(n, s, np.int32), "value": values[s].copy()}
                for s, n in enumerate(rows)]  # fmt: skip

    def batches():
        out, start, each = [], 0, steps()
        for size in (5, 1, 17, 9, 20, 8):  # batches that cross the group limits
            chunk = each[start : start + size]
            bounds = np.concatenate([[0], np.cumsum([len(c["step"]) for c in chunk])])
            out.append(({k: np.concatenate([c[k] for c in chunk]) for k in chunk[0]}, bounds))
            start += size
        assert start == len(each)
        return out

    for name, limits in (("rows", {"flush_rows": 25, "flush_steps": 1000}),
                         ("steps", {"flush_rows": 10**6, "flush_steps": 7})):  # fmt: skip
        one = _groups(tmp_path, f"one-{name}", [(c, None) for c in steps()], **limits)
        together = _groups(tmp_path, f"together-{name}", batches(), **limits)
        assert together == one
        assert len(one[0]) > 4  # several groups, cut inside batches
        assert one[1] == [s for s, n in enumerate(rows) for _ in range(n)]


def test_row_groups_carry_statistics_for_step_and_time_only(tmp_path):
    """A reader narrowing by step skips row groups by their min/max; the measures
    carry none (they would let nothing be skipped, and took 21-28 % of the write)."""
    schema = pa.schema([("step", pa.int32()), ("time", pa.float64()), ("ttc", pa.float32())])
    writer = PartWriter(tmp_path / "t", schema, flush_rows=10, flush_steps=1000)
    for step in range(4):  # 5 rows a step: groups of steps 0-1 and 2-3
        writer.append({"step": np.full(5, step, np.int32), "time": np.full(5, 0.1 * step),
                       "ttc": np.linspace(0.5, 9.0, 5, dtype=np.float32)})  # fmt: skip
    writer.close()
    (part,) = writer.files
    meta = pq.ParquetFile(part).metadata
    steps = [meta.row_group(k).column(0).statistics for k in range(meta.num_row_groups)]
    assert [(s.min, s.max) for s in steps] == [(0, 1), (2, 3)]
    times = meta.row_group(1).column(1).statistics
    assert (times.min, times.max) == (0.2, 0.1 * 3)
    assert not meta.row_group(0).column(2).is_stats_set
    # the filter still finds its rows (there is just no group it can skip by ttc)
    got = pq.read_table(part, filters=[("step", ">=", 2), ("ttc", "<", 1.0)])
    assert got.column("step").to_pylist() == [2, 3]


def test_a_table_without_step_or_time_keeps_statistics_on_every_column(tmp_path):
    schema = pa.schema([("event_id", pa.string()), ("trigger_time", pa.float64())])
    writer = PartWriter(tmp_path / "e", schema)
    writer.append({"event_id": np.array(["a", "b"], dtype=object),
                   "trigger_time": np.array([3.0, 1.0])}, np.array([0, 2]))  # fmt: skip
    writer.close()
    group = pq.ParquetFile(writer.files[0]).metadata.row_group(0)
    assert [group.column(k).is_stats_set for k in range(2)] == [True, True]
    assert (group.column(1).statistics.min, group.column(1).statistics.max) == (1.0, 3.0)


def test_pair_agents_are_gathered_on_the_writer_thread_also_across_a_cut(tmp_path):
    """A batch's pairs carry their agents' rows (PairAgents); a group full in the middle
    of the batch cuts them, and each group gathers its own rows' ids, kinds and angles."""
    from bridge.store.encounters import conflict_angles_deg
    from bridge.store.sinks import PairAgents, gather_pair_agents

    rng = np.random.default_rng(3)
    agents = 40
    codes = rng.permutation(1000)[:agents].astype(np.int32)
    kind = rng.integers(0, 6, agents).astype(np.int32)
    heading = rng.uniform(-np.pi, np.pi, agents)
    i, j = (rng.integers(0, agents, 30).astype(np.int32) for _ in range(2))
    step = np.repeat(np.arange(3, dtype=np.int32), 10)  # three steps of ten pairs
    schema = pa.schema([("step", pa.int32()), ("ego_id", pa.int32()), ("other_id", pa.int32()),
                        ("ego_kind", pa.int32()), ("other_kind", pa.int32())])  # fmt: skip
    seen = []

    def on_group(chunks):
        gather_pair_agents(chunks)
        seen.append(np.concatenate([c["_angle"] for c in chunks]))

    writer = PartWriter(tmp_path / "t", schema, flush_rows=15, flush_steps=100,
                        on_group=on_group)  # fmt: skip
    batch = {"step": step, PairAgents.KEY: PairAgents(i, j, codes, kind, heading)}
    writer.append(batch, np.array([0, 10, 20, 30]))
    writer.close()
    assert [len(angles) for angles in seen] == [20, 10]  # cut after the second step
    table = pa.concat_tables([pq.read_table(f) for f in writer.files])
    assert table.column("step").to_pylist() == step.tolist()
    assert table.column("ego_id").to_pylist() == codes[i].tolist()
    assert table.column("other_id").to_pylist() == codes[j].tolist()
    assert table.column("ego_kind").to_pylist() == kind[i].tolist()
    assert table.column("other_kind").to_pylist() == kind[j].tolist()
    assert np.array_equal(np.concatenate(seen), conflict_angles_deg(heading[i], heading[j]))


def test_each_row_group_carries_the_dictionary_words_it_uses(tmp_path):
    # a long run's vocabulary: every id since the start, where a group uses a few
    words = pa.array([f"v{k}" for k in range(100_000)], type=pa.string())
    coded = pa.dictionary(pa.int32(), pa.string())
    schema = pa.schema([("step", pa.int32()), ("agent_id", coded)])
    writer = PartWriter(tmp_path / "t", schema, flush_steps=1,
                        dictionaries=lambda: {"agent_id": words})  # fmt: skip
    for step, codes in enumerate(([7, 99_999], [99_999, 123, 7])):
        writer.append({"step": np.full(len(codes), step, np.int32),
                       "agent_id": np.array(codes, np.int32)})  # fmt: skip
    writer.close()
    (part,) = writer.files
    file = pq.ParquetFile(part)
    assert file.metadata.num_row_groups == 2
    groups = [file.read_row_group(k).column("agent_id").chunk(0) for k in range(2)]
    assert [len(g.dictionary) for g in groups] == [2, 3]
    assert [g.to_pylist() for g in groups] == [["v7", "v99999"], ["v99999", "v123", "v7"]]
