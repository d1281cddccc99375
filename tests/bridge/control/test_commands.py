"""The command format: JSON and Arrow rows -> checked Commands, errors that name the field."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pyarrow as pa
import pytest

from bridge.control.commands import MAX_COMMANDS, ControlError, parse_commands

ARROW = "application/vnd.apache.arrow.stream"


def arrow_stream(table: pa.Table, compression: str | None = None) -> bytes:
    sink = pa.BufferOutputStream()
    options = pa.ipc.IpcWriteOptions(compression=compression)
    with pa.ipc.new_stream(sink, table.schema, options=options) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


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
        (b'[{"agent_id": "a", "release": true, "lane_change": "left"}]',
         r"release takes no other field \(got lane_change\)"),
        (b'[{"agent_id": "a", "release": true, "length": 4}]', r"no other field \(got length\)"),
        (b'[{"agent_id": "a", "release": true, "kind": "car"}]', r"no other field \(got kind\)"),
        (b'[{"agent_id": "a", "add": "false", "x": 0, "y": 0, "heading": 0}]',
         "add must be true or false, got 'false'"),
        (b'[{"agent_id": "a", "release": "no"}]', "release must be true or false, got 'no'"),
        (b'[{"agent_id": "a", "release": 1}]', "release must be true or false, got 1"),
        (b'[{"agent_id": "a", "add": 0, "speed": 3}]', "add must be true or false, got 0"),
        (b'[{"agent_id": "a", "kind": "bus", "speed": 3}]', "kind is only for add"),
        (b'[{"agent_id": "a", "length": 9, "x": 0, "y": 0, "heading": 0}]',
         "length is only for add"),
        (b'[{"agent_id": "a", "width": 2, "speed": 3}]', "width is only for add"),
        (b'[{"agent_id": "a", "speed": 3}, {"agent_id": "a", "speed": 4}]', "two commands for 'a'"),
        (b"\x00\x01 not arrow", "neither JSON nor an Arrow IPC stream"),
    ],
)  # fmt: skip
def test_bad_commands_are_refused_with_the_field_named(payload, message):
    with pytest.raises(ControlError, match=message):
        parse_commands(payload)


def test_false_flags_are_absent_ones():
    (command,) = parse_commands(b'[{"agent_id": "a", "add": false, "release": false, "speed": 3}]')
    assert not command.add and not command.release and command.speed == 3.0


def test_arrow_flags_must_be_booleans():
    ints = pa.table({"agent_id": ["a"], "release": pa.array([1], pa.int8())})
    with pytest.raises(ControlError, match="column 'release' must hold booleans, got int8"):
        parse_commands(arrow_stream(ints), ARROW)
    strings = pa.table({"agent_id": ["a"], "add": ["false"], "x": [0.0], "y": [0.0],
                        "heading": [0.0]})  # fmt: skip
    with pytest.raises(ControlError, match="column 'add' must hold booleans, got string"):
        parse_commands(arrow_stream(strings), ARROW)


def test_an_arrow_table_may_add_one_vehicle_and_steer_another():
    # one column for every row: the steered vehicle's length is NaN there, which is
    # "absent" (docs/control.md), not a size for a vehicle that has one
    rows = pa.table({"agent_id": ["new", "old"], "add": [True, None], "x": [1.0, 2.0],
                     "y": [0.0, 0.0], "heading": [0.0, 0.0], "speed": [5.0, 6.0],
                     "length": [4.0, float("nan")], "width": [1.8, None]})  # fmt: skip
    added, steered = parse_commands(arrow_stream(rows), ARROW)
    assert added.add and added.length == 4.0 and added.width == 1.8
    assert not steered.add and steered.length is None and steered.speed == 6.0


def test_a_compressed_arrow_stream_is_refused_before_it_is_decompressed():
    rows = pa.table({"agent_id": ["a", "b"], "speed": [3.0, 4.0]})
    assert len(parse_commands(arrow_stream(rows), ARROW)) == 2  # the same, uncompressed
    for codec in ("zstd", "lz4"):
        with pytest.raises(ControlError, match="compressed Arrow IPC batches are not accepted"):
            parse_commands(arrow_stream(rows, codec), ARROW)
    # 2 KB that state 40 MB once decompressed, with a column no command has: refused
    # by the schema, before any batch is read
    bomb = pa.table({"agent_id": pa.nulls(5_000_000), "bogus": np.zeros(5_000_000)})
    payload = arrow_stream(bomb, "zstd")
    assert len(payload) < 100_000
    with pytest.raises(ControlError, match="unknown field.s. bogus"):
        parse_commands(payload, ARROW)


def test_arrow_rows_are_counted_before_they_are_decoded():
    # a null column has no buffers: 3 million rows in a few hundred bytes, which as
    # Python rows would take hundreds of MB
    many = pa.table({"agent_id": pa.nulls(3_000_000)})
    payload = arrow_stream(many)
    assert len(payload) < 1000
    tracemalloc.start()
    try:
        with pytest.raises(ControlError) as refused:
            parse_commands(payload, ARROW)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 5_000_000  # no row became a Python object
    assert f"more than {MAX_COMMANDS} commands in one message" in str(refused.value)


def test_arrow_columns_of_the_wrong_type_are_refused_by_name():
    table = pa.table({"agent_id": ["a"], "speed": pa.array([[1.0, 2.0]])})
    with pytest.raises(
        ControlError, match="column 'speed' must hold numbers, got list<item: double>"
    ):
        parse_commands(arrow_stream(table), ARROW)
    table = pa.table({"agent_id": pa.array(["a"]).dictionary_encode(), "speed": [3]})
    assert parse_commands(arrow_stream(table), ARROW)[0].speed == 3.0  # ints, dictionary ids
