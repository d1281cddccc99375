"""What the page draws for one step, on hand-built tables whose answer is on paper."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa
import pytest

from bridge.dashboard.frames import (
    BadMeasure,
    agent_values,
    frame_message,
    measure_infos,
    pair_series,
    top_pairs,
)

INF = math.inf


def agents_table(step=7):
    return pa.table(
        {
            "step": pa.array([step] * 3, pa.int32()),
            "time": [0.7] * 3,
            "agent_id": pa.array(["a", "b", "c"]).dictionary_encode(),
            "kind": ["car", "car", "truck"],
            "x": [0.0, 10.0, 30.0],
            "y": [0.0, 0.0, 3.5],
            "heading": [0.0, 0.0, math.pi],
            "length": [4.5, 4.5, 12.0],
            "width": [1.8, 1.8, 2.5],
            "field_total": [300.0, 50.0, 0.0],
        }
    )


def pairs_table(step=7):
    # ordered pairs: a->b, b->a, a->c, c->b; field (higher riskier), ttc (lower riskier)
    return pa.table(
        {
            "step": pa.array([step] * 4, pa.int32()),
            "time": [0.7] * 4,
            "ego_id": ["a", "b", "a", "c"],
            "other_id": ["b", "a", "c", "b"],
            "field": pa.array([200.0, 50.0, 100.0, float("nan")], pa.float32()),
            "ttc": pa.array([2.0, INF, 5.0, 1.0], pa.float32()),
        }
    )


def test_agent_values_take_the_riskiest_pair_as_ego_in_the_measures_direction():
    agents, pairs = agents_table(), pairs_table()
    ttc, ego, other = agent_values(agents, pairs, "ttc", higher_is_riskier=False)
    # a: min(2, 5) = 2; b: inf (its only pair is not closing); c: 1
    assert ttc.tolist() == [2.0, INF, 1.0]
    assert ego.tolist() == [0, 1, 0, 2] and other.tolist() == [1, 0, 2, 1]
    # the field has a per-agent total in the agents table (eq. 5): that one is shown
    field, _, _ = agent_values(agents, pairs, "field", higher_is_riskier=True)
    assert field.tolist() == [300.0, 50.0, 0.0]
    # without it, the riskiest pair as ego; NaN pairs ignored, no pair -> NaN
    field, _, _ = agent_values(agents.drop_columns(["field_total"]), pairs, "field", True)
    assert field[:2].tolist() == [200.0, 50.0] and np.isnan(field[2])


def test_top_pairs_keep_one_order_per_pair_riskiest_first():
    values = np.array([200.0, 50.0, 100.0, np.nan])
    ego, other = np.array([0, 1, 0, 2]), np.array([1, 0, 2, 1])
    # a-b (200, its riskier order), then a-c (100); b->a is the same pair; NaN left out
    assert top_pairs(values, ego, other, True, 10).tolist() == [0, 2]
    assert top_pairs(values, ego, other, True, 1).tolist() == [0]
    ttc = np.array([2.0, INF, 5.0, 1.0])
    # lower is riskier: c->b (1 s), a->b (2 s), a->c (5 s); inf ranks last, b->a is a-b
    assert top_pairs(ttc, ego, other, False, 10).tolist() == [3, 0, 2]


def test_frame_message_is_json_ready_and_counts_what_is_drawn():
    message = frame_message("r1", agents_table(), pairs_table(), "ttc", top=2)
    assert message["step"] == 7 and message["time"] == pytest.approx(0.7)
    assert message["pairs"] == 4 and message["agents"]["id"] == ["a", "b", "c"]
    assert message["agents"]["value"] == [2.0, None, 1.0]  # inf is not JSON: None
    assert [(p["ego"], p["other"], p["value"]) for p in message["top"]] == [
        ("c", "b", 1.0),
        ("a", "b", 2.0),
    ]
    assert message["levels"] == {"safe": 4.5, "danger": 1.5, "log": False}


def test_pair_series_follows_one_ordered_pair_over_steps():
    tables = [pairs_table(step=k).set_column(1, "time", pa.array([k / 10] * 4)) for k in (1, 2)]
    series = pair_series(tables, "a", "c", ["field", "ttc"])
    assert series["time"] == [0.1, 0.2]
    assert series["series"] == {"field": [100.0, 100.0], "ttc": [5.0, 5.0]}
    assert pair_series(tables, "c", "a", ["field"])["time"] == []


def with_columns(table: pa.Table, columns) -> pa.Table:
    text = columns if isinstance(columns, str) else json.dumps(columns)
    return table.replace_schema_metadata({"risknet.columns": text})


def test_measures_are_the_numeric_columns_the_metadata_ranks():
    # whoever publishes on Zenoh writes this metadata: an id column ranked as a measure,
    # an entry that is no object, a unit that is no string
    columns = {
        "field": {"unit": "N", "higher_is_riskier": True},
        "ttc": {"unit": {"html": 1}, "higher_is_riskier": False},
        "ego_id": {"unit": "", "higher_is_riskier": True},
        "other_id": [1],
    }
    infos = measure_infos(with_columns(pairs_table(), columns).schema)
    assert sorted(infos) == ["field", "ttc"]
    assert infos["field"].unit == "N" and infos["ttc"].unit == ""
    for junk in ("[1]", "not json", '"x"'):
        assert measure_infos(with_columns(pairs_table(), junk).schema) == {}
    message = frame_message("r", agents_table(), with_columns(pairs_table(), columns), "field")
    assert message["measures"] == ["field", "ttc"]


def test_a_column_without_numbers_is_refused_as_measure():
    with pytest.raises(BadMeasure, match="measure 'ego_id': .* holds no numbers"):
        frame_message("r1", agents_table(), pairs_table(), "ego_id")
    # a measure the step does not have: drawn grey (the page's choice may come first)
    message = frame_message("r1", agents_table(), pairs_table(), "drac")
    assert message["agents"]["value"] == [None, None, None] and message["top"] == []
