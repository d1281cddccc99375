"""The command format: JSON and Arrow rows -> checked Commands, errors that name the field."""

from __future__ import annotations

import json

import pyarrow as pa
import pytest

from bridge.control.commands import ControlError, parse_commands


def test_json_and_arrow_give_the_same_commands():
    rows = [
        {"agent_id": "a", "speed": 12.5},
        {"agent_id": "b", "x": 10.0, "y": -2.0, "heading": 0.5, "speed": 20.0},
        {"agent_id": "c", "accel": -2.0, "lane_change": "left"},
        {"agent_id": "d", "release": True},
        {"agent_id": "e", "add": True, "kind": "truck", "length": 12.0, "x": 1.0, "y": 2.0,
         "heading": 0.0, "speed": 15.0},
    ]  # fmt: skip
    from_json = parse_commands(json.dumps(rows).encode())
    sink = pa.BufferOutputStream()
    names = sorted({name for row in rows for name in row})
    table = pa.table({n: [row.get(n) for row in rows] for n in names})  # absent: null
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    from_arrow = parse_commands(sink.getvalue().to_pybytes(), "application/vnd.apache.arrow.stream")
    assert from_json == from_arrow
    assert from_json[0].speed == 12.5 and not from_json[0].has_pose
    assert from_json[4].add and from_json[4].kind == "truck" and from_json[4].has_pose
    assert parse_commands(b'{"commands": []}') == [] == parse_commands(b"")


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"[{", "malformed JSON"),
        (b'{"agent_id": "a"}', "expected a JSON list"),
        (b'[{"speed": 3}]', "command 0: agent_id must be a non-empty string"),
        (b'[{"agent_id": "a", "spede": 3}]', "unknown field.s. spede"),
        (b'[{"agent_id": "a", "x": 1, "y": 2}]', "a pose needs x, y and heading together"),
        (b'[{"agent_id": "a", "speed": -1}]', "speed must be >= 0"),
        (b'[{"agent_id": "a", "speed": "fast"}]', "speed must be a number"),
        (b'[{"agent_id": "a", "lane_change": "up"}]', "lane_change must be 'left' or 'right'"),
        (b'[{"agent_id": "a", "add": true, "speed": 3}]', "add needs a pose"),
        (b'[{"agent_id": "a", "add": true, "kind": "pedestrian", "x": 0, "y": 0, "heading": 0}]',
         "kind 'pedestrian' is not one of"),
        (b'[{"agent_id": "a", "release": true, "speed": 3}]', "release takes no other field"),
        (b'[{"agent_id": "a", "speed": 3}, {"agent_id": "a", "speed": 4}]', "two commands for 'a'"),
        (b"\x00\x01 not arrow", "neither JSON nor an Arrow IPC stream"),
    ],
)  # fmt: skip
def test_bad_commands_are_refused_with_the_field_named(payload, message):
    with pytest.raises(ControlError, match=message):
        parse_commands(payload)
