"""The sink's coded columns give the same Arrow tables as the plain string path."""

import numpy as np
import pandas as pd

from bridge.store.tables import (
    AGENTS_SCHEMA,
    KIND_DICTIONARY,
    Vocabulary,
    agents_columns,
    build_table,
    coded_agents_columns,
    coded_pairs_columns,
    pairs_columns,
    pairs_schema,
)
from risknet.engine import score_frame
from risknet.frame import Frame


def step(seed, n=30, offset=0):
    rng = np.random.default_rng(seed)
    ids = [f"v{k + offset}" for k in range(n)]
    frame = Frame.from_kinematics(
        step=seed, time=seed * 0.1, agent_id=ids, kind=rng.integers(0, 6, n).astype(np.int8),
        x=rng.uniform(0, 80, n), y=rng.uniform(0, 20, n), heading=rng.uniform(-3, 3, n),
        speed=rng.uniform(0, 30, n), length=np.full(n, 4.5), width=np.full(n, 1.8),
        lane=rng.choice(["a_0", "a_1", ""], n), lane_pos=rng.uniform(0, 80, n),
        leader_id=rng.choice(ids + [""] * n, n), leader_gap=rng.uniform(0, 50, n),
    )  # fmt: skip
    return score_frame(frame)


def test_coded_columns_equal_string_columns():
    ids, lanes = Vocabulary(), Vocabulary()
    steps = [step(0), step(1, offset=10), step(2, offset=25)]  # agents come and go
    coded_agents, coded_pairs = [], []
    for scores in steps:
        agents, codes = coded_agents_columns(scores, ids, lanes)
        coded_agents.append(agents)
        coded_pairs.append(coded_pairs_columns(scores, codes))
    schema = pairs_schema(steps[0].measures)
    agents_dicts = {"agent_id": ids.dictionary(), "leader_id": ids.dictionary(),
                    "kind": KIND_DICTIONARY, "lane": lanes.dictionary()}  # fmt: skip
    pairs_dicts = {"ego_id": ids.dictionary(), "other_id": ids.dictionary(),
                   "ego_kind": KIND_DICTIONARY, "other_kind": KIND_DICTIONARY}  # fmt: skip
    fast_agents = build_table(coded_agents, AGENTS_SCHEMA, agents_dicts)
    slow_agents = build_table([agents_columns(s) for s in steps], AGENTS_SCHEMA)
    fast_pairs = build_table(coded_pairs, schema, pairs_dicts)
    slow_pairs = build_table([pairs_columns(s) for s in steps], schema)
    assert fast_pairs.num_rows > 100
    # Same values once dictionaries are decoded (NaN equal to NaN).
    pd.testing.assert_frame_equal(decoded(fast_agents), decoded(slow_agents))
    pd.testing.assert_frame_equal(decoded(fast_pairs), decoded(slow_pairs))


def decoded(table):
    frame = table.to_pandas()
    for col in frame.columns:
        if isinstance(frame[col].dtype, pd.CategoricalDtype):
            frame[col] = frame[col].astype(str)
    return frame


def test_vocabulary_codes_are_stable():
    vocab = Vocabulary()
    first = vocab.codes(np.array(["b", "a", "b"], dtype=object))
    second = vocab.codes(np.array(["c", "a"], dtype=object))
    assert first.tolist() == [0, 1, 0] and second.tolist() == [2, 1]
    assert vocab.dictionary().to_pylist() == ["b", "a", "c"]


def test_vocabulary_new_words_among_known_ones_and_the_dictionary_kept_up():
    vocab = Vocabulary()
    vocab.codes(np.array(["a", "b"], dtype=object))
    before = vocab.dictionary()
    assert vocab.dictionary() is before  # nothing added: the same array again
    # new words between known ones, one of them twice: codes in order of first appearance
    got = vocab.codes(np.array(["b", "d", "a", "c", "d", ""], dtype=object))
    assert got.tolist() == [1, 2, 0, 3, 2, 4]
    assert vocab.dictionary().to_pylist() == ["a", "b", "d", "c", ""]
    assert before.to_pylist() == ["a", "b"]  # a flush's snapshot does not change
    assert vocab.codes(np.array([], dtype=object)).tolist() == []
    assert [vocab.word(k) for k in (3, 0)] == ["c", "a"]


def test_a_row_group_of_a_long_run_carries_only_the_ids_it_uses(tmp_path):
    # Parquet writes a column's dictionary into every row group: with the run's whole
    # vocabulary there, each group of a long run carried every id seen since its start
    import pyarrow.parquet as pq

    vocab = Vocabulary()
    vocab.codes(np.array([f"gone{k}" for k in range(200_000)], dtype=object))
    scores = step(7)
    chunks = [coded_pairs_columns(scores, vocab.codes(scores.frame.agent_id))]
    schema = pairs_schema(list(scores.measures))
    dictionaries = {"ego_id": vocab.dictionary(), "other_id": vocab.dictionary(),
                    "ego_kind": KIND_DICTIONARY, "other_kind": KIND_DICTIONARY}  # fmt: skip
    table = build_table(chunks, schema, dictionaries, compact=True)
    assert len(table["ego_id"].chunk(0).dictionary) <= 30  # the step's 30 agents at most
    expected = build_table([pairs_columns(scores)], schema)  # the plain string path
    for name in ("ego_id", "other_id"):
        assert table[name].to_pylist() == expected[name].to_pylist()
    pq.write_table(table, tmp_path / "part.parquet")
    assert (tmp_path / "part.parquet").stat().st_size < 100_000  # 200,000 ids: ~2 MB
    # a short run's vocabulary is kept as it is (every group shares it)
    small = Vocabulary()
    codes = small.codes(scores.frame.agent_id)
    short = build_table([coded_pairs_columns(scores, codes)], schema,
                        {**dictionaries, "ego_id": small.dictionary(),
                         "other_id": small.dictionary()}, compact=True)  # fmt: skip
    assert short["ego_id"].chunk(0).dictionary.equals(small.dictionary())
