"""External commands: their format (JSON or Arrow IPC, one row per agent) and checks.

One command row names an agent (``agent_id``) and says what to do with it at the
next step (docs/control.md):

- ``add: true`` with ``kind`` (default ``car``), optionally ``length``/``width`` [m],
  and a pose: a new external vehicle (``kind``, ``length`` and ``width`` only here:
  a vehicle in the simulation keeps its own);
- a pose: ``x, y`` [m, box centre], ``heading`` [rad, 0 = +x, counter-clockwise] and
  ``speed`` [m/s]; the vehicle is moved there (SUMO's ``moveToXY``, so the traffic
  around reacts to it);
- or a manoeuvre: ``speed`` [m/s] (the speed after the step), ``accel`` [m/s^2]
  (the speed changes by accel x step length), ``lane_change``: ``left`` or ``right``;
- ``release: true``, alone in its row, hands the agent back to SUMO.

The first command for an existing SUMO vehicle takes it over. In Arrow, a null (or
NaN) field is an absent one, so one table can mix poses and manoeuvres. ``add`` and
``release`` are booleans (JSON true/false, Arrow bool), never strings or numbers.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from risknet.frame import AgentKind

#: the kinds an external vehicle may have (a pedestrian is not a SUMO vehicle)
VEHICLE_KINDS = tuple(k.label for k in AgentKind if k is not AgentKind.PEDESTRIAN)
#: [commands] most rows one message may carry
MAX_COMMANDS = 10_000
#: [bytes] most bytes of one command message
MAX_COMMAND_BYTES = 8 * 1024 * 1024
FIELDS = (
    "agent_id", "add", "kind", "length", "width", "x", "y", "heading", "speed", "accel",
    "lane_change", "release",
)  # fmt: skip


class ControlError(ValueError):
    """A command the run cannot follow (bad format, unknown agent, pose off the network)
    or a controller that does not answer; the run ends with this one line."""


@dataclass(frozen=True)
class Command:
    agent_id: str
    add: bool = False
    kind: str = "car"
    length: float | None = None  # [m]
    width: float | None = None  # [m]
    x: float | None = None  # [m] box centre
    y: float | None = None
    heading: float | None = None  # [rad]
    speed: float | None = None  # [m/s]
    accel: float | None = None  # [m/s^2]
    lane_change: str | None = None  # "left" | "right"
    release: bool = False

    @property
    def has_pose(self) -> bool:
        return self.x is not None


def _number(row: dict, name: str, where: str) -> float | None:
    value = row.get(name)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ControlError(f"{where}: {name} must be a number, got {value!r}")
    value = float(value)
    if math.isnan(value):
        return None
    if not math.isfinite(value):
        raise ControlError(f"{where}: {name} must be finite, got {value}")
    return value


def command_from_row(row: dict, index: int) -> Command:
    """One row (a dict) -> a checked Command; ControlError naming the field otherwise."""
    unknown = sorted(set(row) - set(FIELDS))
    if unknown:
        raise ControlError(f"command {index}: unknown field(s) {', '.join(unknown)}")
    agent_id = row.get("agent_id")
    if not isinstance(agent_id, str) or not agent_id:
        raise ControlError(f"command {index}: agent_id must be a non-empty string")
    where = f"command for {agent_id!r}"
    numbers = {n: _number(row, n, where) for n in ("length", "width", "x", "y", "heading")}
    numbers.update(speed=_number(row, "speed", where), accel=_number(row, "accel", where))
    add, release = _flag(row, "add", where), _flag(row, "release", where)
    kind = row.get("kind") or "car"
    if kind not in VEHICLE_KINDS:
        raise ControlError(f"{where}: kind {kind!r} is not one of {', '.join(VEHICLE_KINDS)}")
    lane_change = row.get("lane_change")
    if lane_change not in (None, "left", "right"):
        raise ControlError(f"{where}: lane_change must be 'left' or 'right', got {lane_change!r}")
    if release:
        # judged on the row, not the Command: an absent kind reads as "car" there
        others = [n for n, v in numbers.items() if v is not None]
        others += [n for n in ("kind", "lane_change") if row.get(n) is not None]
        others += ["add"] if add else []
        if others:
            raise ControlError(f"{where}: release takes no other field (got {', '.join(others)})")
    elif not add:
        # a vehicle's kind and size are read once when it enters the simulation, so
        # changing them later would misplace its box; an added one gets them before
        # (the sizes as read: null or NaN is absent, as in an Arrow table's other rows)
        given = [n for n in ("length", "width") if numbers.get(n) is not None]
        given += ["kind"] if row.get("kind") is not None else []
        if given:
            raise ControlError(f"{where}: {given[0]} is only for add (a vehicle keeps its own)")
    command = Command(
        agent_id=agent_id, add=add, kind=kind, lane_change=lane_change, release=release, **numbers
    )
    _check(command, where)
    return command


def _flag(row: dict, name: str, where: str) -> bool:
    value = row.get(name)
    if value is None:
        return False
    if not isinstance(value, bool):  # "false" or 0 would read as true or slip through
        raise ControlError(f"{where}: {name} must be true or false, got {value!r}")
    return value


def _check(c: Command, where: str) -> None:
    pose = [c.x, c.y, c.heading]
    if any(v is not None for v in pose) and not all(v is not None for v in pose):
        raise ControlError(f"{where}: a pose needs x, y and heading together")
    for name in ("length", "width"):
        value = getattr(c, name)
        if value is not None and value <= 0:
            raise ControlError(f"{where}: {name} must be > 0, got {value}")
    if c.speed is not None and c.speed < 0:
        raise ControlError(f"{where}: speed must be >= 0, got {c.speed}")
    if c.add and not c.has_pose:
        raise ControlError(f"{where}: add needs a pose (x, y, heading)")
    if c.has_pose and (c.accel is not None or c.lane_change is not None):
        raise ControlError(
            f"{where}: a pose and a manoeuvre (accel, lane_change) exclude each other"
        )
    if c.speed is not None and c.accel is not None:
        raise ControlError(f"{where}: give speed or accel, not both")


def parse_commands(payload: bytes, encoding: str = "") -> list[Command]:
    """A controller's message (JSON list or ``{"commands": [...]}``, or an Arrow IPC
    stream, by its encoding or, without one, by its first byte) -> Commands."""
    if len(payload) > MAX_COMMAND_BYTES:
        raise ControlError(
            f"commands of {len(payload)} bytes, over the limit of {MAX_COMMAND_BYTES}"
        )
    stripped = payload.lstrip()
    if "json" in encoding or stripped[:1] in (b"[", b"{") or not stripped:
        rows = _json_rows(stripped)
    else:
        rows = _arrow_rows(payload)
    if len(rows) > MAX_COMMANDS:
        raise ControlError(f"{len(rows)} commands in one message, over the limit of {MAX_COMMANDS}")
    commands = [command_from_row(row, k) for k, row in enumerate(rows)]
    seen: set[str] = set()
    for c in commands:
        if c.agent_id in seen:
            raise ControlError(f"two commands for {c.agent_id!r} in one message")
        seen.add(c.agent_id)
    return commands


def _json_rows(payload: bytes) -> list[dict]:
    if not payload:
        return []
    try:
        data = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ControlError(f"commands: malformed JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("commands", None)
    if not isinstance(data, list) or not all(isinstance(row, dict) for row in data):
        raise ControlError('commands: expected a JSON list of objects or {"commands": [...]}')
    return data


#: the Arrow types each column may have (a null column: all absent)
_STRING_COLUMNS = ("agent_id", "kind", "lane_change")
_BOOL_COLUMNS = ("add", "release")


def _arrow_rows(payload: bytes) -> list[dict]:
    """The rows of an Arrow IPC stream, its columns and row count checked before any
    row is decoded (a compressed stream is refused unread: it states its own
    decompressed size, so a few KiB could ask for gigabytes)."""
    import pyarrow as pa

    from bridge.live.codec import IpcStreamError, refuse_compressed

    try:
        reader = pa.ipc.open_stream(pa.py_buffer(payload))  # reads the schema only
    except (pa.ArrowInvalid, OSError) as exc:
        raise ControlError(f"commands: neither JSON nor an Arrow IPC stream ({exc})") from None
    _check_schema(reader.schema)
    try:
        refuse_compressed(payload)
    except IpcStreamError as exc:
        raise ControlError(f"commands: {exc}") from None
    batches, rows = [], 0
    while True:
        try:
            batch = reader.read_next_batch()  # uncompressed: views of the payload
        except StopIteration:
            break
        except (pa.ArrowInvalid, OSError) as exc:
            raise ControlError(f"commands: unreadable Arrow batch ({exc})") from None
        rows += batch.num_rows
        if rows > MAX_COMMANDS:
            raise ControlError(f"more than {MAX_COMMANDS} commands in one message, the limit")
        batches.append(batch)
    table = pa.Table.from_batches(batches, reader.schema)
    return [{k: v for k, v in row.items() if v is not None} for row in table.to_pylist()]


def _check_schema(schema) -> None:
    import pyarrow as pa

    unknown = sorted(set(schema.names) - set(FIELDS))
    if unknown:
        raise ControlError(f"commands: unknown field(s) {', '.join(unknown)}")
    if "agent_id" not in schema.names:
        raise ControlError("commands: the Arrow table has no agent_id column")
    if len(set(schema.names)) != len(schema.names):
        raise ControlError("commands: the Arrow table has a column twice")
    for field in schema:
        t = field.type
        if pa.types.is_null(t):
            continue
        if field.name in _STRING_COLUMNS:
            if pa.types.is_dictionary(t):
                t = t.value_type
            ok, want = pa.types.is_string(t) or pa.types.is_large_string(t), "strings"
        elif field.name in _BOOL_COLUMNS:
            ok, want = pa.types.is_boolean(t), "booleans"
        else:
            ok, want = pa.types.is_integer(t) or pa.types.is_floating(t), "numbers"
        if not ok:
            raise ControlError(
                f"commands: column {field.name!r} must hold {want}, got {field.type}"
            )


def encode_commands(commands: list[dict]) -> bytes:
    """Commands as the JSON a controller replies with (for controllers in Python)."""
    return json.dumps(commands, separators=(",", ":")).encode()
