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
