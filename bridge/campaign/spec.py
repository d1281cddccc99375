"""A campaign file: its schema, how it is checked (file, line and key in every error), and
the runs it plans, each with a deterministic id."""

from __future__ import annotations

import collections
import hashlib
import itertools
import json
import math
import re
import shlex
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sumo_scenarios
from bridge.live.options import LiveOptions, ZenohConfigError
from bridge.sim.spec import (
    DEFAULT_DURATION_S,
    DEFAULT_STEP_LENGTH_S,
    FORECAST_MODELS,
    RunSpec,
    check_forecast_params,
)
from bridge.store.layout import DEFAULT_FLUSH_STEPS

#: a fired event "made a conflict" when its actor-target TTC fell below this, or they touched
CONFLICT_TTC_S = 1.5

#: top-level keys of a campaign file and what they hold
TOP_KEYS = {
    "name": "campaign name (string, required)",
    "description": "free text",
    "duration": "simulated seconds per run (number in (0, 86400], default 60)",
    "step_length": "SUMO step length in seconds (number in (0, 10], default 0.1)",
    "seeds": "seeds of every run: an integer, a list of integers or {start, count} (required)",
    "matrix": "the [[matrix]] entries (at least one)",
    "out": "dataset root folder (string; --out wins; default risknet-data)",
    "workers": "parallel runs (integer > 0; --workers wins; default: CPU count)",
    "sumo_args": "extra SUMO options passed unchanged (string or list of strings)",
    "config": "engine parameter file, relative to the campaign file (string)",
    "engine": "engine parameters, the same tables as a --config file",
    "flush_steps": "steps per Parquet row group (integer > 0, default 200)",
    "run_timeout": "wall seconds a run may take before it is stopped and recorded failed "
    "(number > 0; --run-timeout wins; default: no limit)",
    "forecast": 'risk forecasting in every run: "learned", "cv" or "ca" (default: none)',
    "zenoh": "publish over Zenoh: false (default), true, or {connect = [ENDPOINT, ...]}",
}
MATRIX_KEYS = {
    "scenario": "scenario family (string, required)",
    "params": "scenario parameters; a list value sweeps that parameter",
    "events": 'list of event lists, e.g. [[], ["cut_in"]] (default [[]]: no events)',
    "seeds": "seeds for this entry (overrides the top-level seeds)",
    "duration": "simulated seconds for this entry (overrides the top-level duration)",
}
ZENOH_KEYS = {"connect": "Zenoh endpoints to join (list of strings)"}


class CampaignError(ValueError):
    """A user error in a campaign file or its options; the message is one line."""


# -- locating a key in the file, for the error line ----------------------------------------
_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]\[]+?)\s*\]\]?\s*(#.*)?$")


class _Source:
    """Finds the line of a key path such as ``("matrix", 1, "events", 2)`` in TOML text.

    tomllib gives no positions, so this reads the lines: the ``k``-th
    ``[[matrix]]`` header opens entry ``k``; a key is the first line of its
    region with ``key =`` (or a ``[... .key]`` header). Good enough for an
    error message; when nothing matches it falls back to the region's start.
    """

    def __init__(self, text: str) -> None:
        self.lines = text.splitlines()
        self.headers: list[tuple[int, str, bool]] = []
        for n, line in enumerate(self.lines, 1):
            m = _HEADER.match(line)
            if m:
                self.headers.append((n, re.sub(r"\s+", "", m.group(2)), m.group(1) == "[["))

    def _find(self, key: str, start: int, end: int, headers_only: bool = False) -> int | None:
        pattern = re.compile(rf"(^|[\s{{,.\[])[\"']?{re.escape(key)}[\"']?\s*(=|\]|\.)")
        header_lines = {n for n, _, _ in self.headers}
        for n in range(start, end + 1):
            if headers_only and n not in header_lines:
                continue
            code = self.lines[n - 1].split("#", 1)[0]
            if pattern.search(code):
                return n
        return None

    def line_of(self, path: Sequence[str | int]) -> int:
        if not self.lines:
            return 1
        last = len(self.lines)
        keys = [k for k in path]
        matrix_headers = [n for n, name, is_array in self.headers if is_array and name == "matrix"]
        if (
            len(keys) >= 2
            and keys[0] == "matrix"
            and isinstance(keys[1], int)
            and keys[1] < len(matrix_headers)
        ):
            k = keys[1]
            start = matrix_headers[k]
            end = matrix_headers[k + 1] - 1 if k + 1 < len(matrix_headers) else last
            names = [key for key in keys[2:] if isinstance(key, str)]
        else:
            first_header = self.headers[0][0] if self.headers else last + 1
            names = [key for key in keys if isinstance(key, str)]
            if not names:
                return 1
            found = self._find(names[0], 1, first_header - 1)
            if found is None:
                found = self._find(names[0], 1, last, headers_only=True)
            if found is None:
                return 1
            start, end, names = found, last, names[1:]
        pos = start
        for name in names:
            found = self._find(name, pos, end)
            if found is None:
                return pos
            pos = found
        # an element of an array written over several lines: its own line
        tail = list(itertools.takewhile(lambda key: isinstance(key, int), reversed(keys)))
        if tail and len(tail) < len(keys) and isinstance(keys[-len(tail) - 1], str):
            return self._element(pos, keys[-len(tail) - 1], tail[::-1]) or pos
        return pos

    def _element(self, line: int, key: str, indices: Sequence[int]) -> int | None:
        """The line where element ``indices`` (nested) of the array assigned to ``key`` on
        ``line`` begins; None where the text does not read as expected."""
        text = "\n".join(self.lines[line - 1 :])
        m = re.search(rf"[\"']?{re.escape(key)}[\"']?\s*=", text)
        if m is None:
            return None
        pos: int | None = m.end()
        for index in indices:
            pos = _array_element(text, pos, index)
            if pos is None:
                return None
        return line + text.count("\n", 0, pos)


def _skip_blank(text: str, i: int) -> int:
    """Past spaces, line breaks and comments."""
    while i < len(text):
        if text[i] in " \t\r\n":
            i += 1
        elif text[i] == "#":
            end = text.find("\n", i)
            i = len(text) if end < 0 else end
        else:
            break
    return i


def _skip_value(text: str, i: int) -> int:
    """Past one TOML value (or an inline table's key) starting at ``i``."""
    c = text[i]
    if c in "\"'":
        quote = c * 3 if text.startswith(c * 3, i) else c
        j = i + len(quote)
        while j < len(text):
            if c == '"' and text[j] == "\\":
                j += 2
            elif text.startswith(quote, j):
                return j + len(quote)
            else:
                j += 1
        return len(text)
    if c in "[{":
        close = "]" if c == "[" else "}"
        j = _skip_blank(text, i + 1)
        while j < len(text) and text[j] != close:
            j = _skip_blank(text, j + 1 if text[j] in ",=" else _skip_value(text, j))
        return j + 1
    j = i
    while j < len(text) and text[j] not in ",]}=#\n":
        j += 1
    return j


def _array_element(text: str, pos: int, index: int) -> int | None:
    """Where element ``index`` of the array starting after ``pos`` begins (None: no such
    element, or no array)."""
    i = _skip_blank(text, pos)
    if i >= len(text) or text[i] != "[":
        return None
    i = _skip_blank(text, i + 1)
    for _ in range(index):
        if i >= len(text) or text[i] == "]":
            return None
        i = _skip_blank(text, _skip_value(text, i))
        if i >= len(text) or text[i] != ",":
            return None
        i = _skip_blank(text, i + 1)
    if i >= len(text) or text[i] == "]":
        return None
    return i


def _key_path(path: Sequence[str | int]) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


class _Bad(Exception):
    def __init__(self, path: Sequence[str | int], message: str) -> None:
        super().__init__(message)
        self.path = tuple(path)
        self.message = message


# -- the campaign --------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannedRun:
    """One run of the campaign, fully resolved."""

    run_id: str
    scenario: str
    params: dict
    events: tuple  # EventSpec
    seed: int
    duration: float
    entry: int  # index of its [[matrix]] entry

    @property
    def events_label(self) -> str:
        """The events with the parameters that differ from their defaults."""
        from bridge.events import get_kind

        labels = []
        for ev in self.events:
            defaults = {p.name: p.default for p in get_kind(ev.kind).params}
            changed = ",".join(f"{k}={v}" for k, v in ev.params if defaults.get(k) != v)
            labels.append(f"{ev.kind}:{changed}" if changed else ev.kind)
        return " + ".join(labels) or "(none)"


@dataclass
class Campaign:
    name: str
    source: Path
    step_length: float
    runs: list[PlannedRun]
    out: str | None = None
    workers: int | None = None
    sumo_args: tuple[str, ...] = ()
    engine: Any = None  # risknet.config.EngineConfig
    flush_steps: int = DEFAULT_FLUSH_STEPS
    zenoh: Any = None  # bridge.live.LiveOptions, or None: Zenoh off
    forecast: str | None = None  # RunSpec.forecast of every run
    run_timeout: float | None = None  # [s] of wall time per run; not part of the run ids
    duplicates: int = 0  # matrix points that expanded to a run already planned

    def spec(self, run: PlannedRun, root: Path) -> RunSpec:
        return RunSpec(
            scenario=run.scenario,
            params=dict(run.params),
            seed=run.seed,
            duration=run.duration,
            step_length=self.step_length,
            out=Path(root).resolve(),
            sumo_args=self.sumo_args,
            engine=self.engine,
            run_id=run.run_id,
            events=run.events,
            campaign=self.name,
            flush_steps=self.flush_steps,
            forecast=self.forecast,
        )


def campaign_run_id(
    name: str,
    scenario: str,
    params: Mapping,
    events: Sequence,
    seed: int,
    duration: float,
    step_length: float,
    engine: Mapping | None = None,
    sumo_args: Sequence[str] = (),
) -> str:
    """``<scenario>-s<seed>-<hash8>``: the same inputs give the same id (resume)."""
    key = {
        "campaign": name,
        "scenario": scenario,
        "params": dict(params),
        "events": [e.to_dict() if hasattr(e, "to_dict") else e for e in events],
        "seed": int(seed),
        "duration": float(duration),
        "step_length": float(step_length),
        "engine": engine or {},
        "sumo_args": list(sumo_args),
    }
    text = json.dumps(key, sort_keys=True, separators=(",", ":"), default=str)
    return f"{scenario}-s{seed}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _type_name(v: object) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a table",
    }.get(type(v), type(v).__name__)


def _check_keys(table: Mapping, allowed: Mapping[str, str], path: tuple, what: str) -> None:
    for key in table:
        if key not in allowed:
            raise _Bad((*path, key), f"unknown key in {what}; allowed: {', '.join(allowed)}")


def _duration(value: object, path: tuple) -> float:
    if not _is_number(value) or not 0 < value <= sumo_scenarios.MAX_DURATION_S:
        raise _Bad(
            path,
            f"expected simulated seconds in (0, {sumo_scenarios.MAX_DURATION_S:g}], got {value!r}",
        )
    return float(value)


def _seeds(value: object, path: tuple) -> list[int]:
    if _is_int(value):
        seeds = [value]
    elif isinstance(value, list):
        if not value:
            raise _Bad(path, "empty list of seeds")
        for k, s in enumerate(value):
            if not _is_int(s) or s < 0:
                raise _Bad((*path, k), f"expected a non-negative integer seed, got {s!r}")
        seeds = list(value)
    elif isinstance(value, dict):
        _check_keys(value, {"start": "", "count": ""}, path, "seeds = {start, count}")
        start, count = value.get("start", 1), value.get("count")
        if not _is_int(start) or start < 0:
            raise _Bad((*path, "start"), f"expected a non-negative integer, got {start!r}")
        if not _is_int(count) or count <= 0:
            raise _Bad((*path, "count"), f"expected a positive integer, got {count!r}")
        if start + count - 1 > sumo_scenarios.MAX_SEED:  # before the list is made
            raise _Bad(path, f"seeds must be at most {sumo_scenarios.MAX_SEED}, "
                             f"got up to {start + count - 1}")  # fmt: skip
        seeds = list(range(start, start + count))
    else:
        raise _Bad(
            path,
            f"expected an integer, a list of integers or {{start, count}}, got {_type_name(value)}",
        )
    if any(s < 0 for s in seeds):
        raise _Bad(path, "seeds must be >= 0")
    if max(seeds) > sumo_scenarios.MAX_SEED:  # SUMO's --seed is a C int
        raise _Bad(path, f"seeds must be at most {sumo_scenarios.MAX_SEED}, got {max(seeds)}")
    dupes = sorted(s for s, n in collections.Counter(seeds).items() if n > 1)
    if dupes:
        raise _Bad(path, f"seed {dupes[0]} listed twice")
    return seeds


def resolve_event_list(
    scenario: str, params: Mapping, items: Sequence, duration: float | None = None
) -> tuple:
    """One event list of a campaign, validated and resolved.

    The single place where campaign events meet the event catalogue: it
    hands each item (``"KIND[:p=v,...]"`` like ``--event``, or a table
    ``{kind = "...", p = v}``) to :func:`bridge.events.resolve_events`, which
    raises :class:`bridge.events.EventError`. Raises ``_Bad`` with the item's
    index. ``duration``: the runs' (an event at or after it is refused).
    """
    from bridge.events import EventError, resolve_events

    out = []
    for k, item in enumerate(items):
        if isinstance(item, dict):
            kind = item.get("kind")
            if not isinstance(kind, str):
                raise _Bad((k,), 'an event table needs kind = "KIND"')
            item = {"kind": kind, "params": {p: v for p, v in item.items() if p != "kind"}}
            # (a table's "params" key is then a parameter of that name: refused as unknown)
        elif not isinstance(item, str):
            raise _Bad(
                (k,),
                f'expected an event "KIND[:param=value,...]" or a table, got {_type_name(item)}',
            )
        try:
            out.extend(resolve_events(scenario, params, [item], duration))
        except EventError as exc:
            raise _Bad((k,), str(exc)) from None
    return tuple(out)


def _zenoh(value: object, path: tuple):
    from bridge.live.bus import check_endpoints

    if value is False:
        return None
    if value is True:
        return LiveOptions(enabled=True)
    if isinstance(value, dict):
        _check_keys(value, ZENOH_KEYS, path, "zenoh")
        connect = value.get("connect", [])
        if not isinstance(connect, list) or not all(isinstance(c, str) for c in connect):
            raise _Bad((*path, "connect"), "expected a list of endpoint strings")
        try:
            check_endpoints("connect", connect)
        except ZenohConfigError as exc:
            raise _Bad((*path, "connect"), str(exc)) from None
        return LiveOptions(enabled=True, connect=tuple(connect))
    raise _Bad(path, f"expected true, false or {{connect = [...]}}, got {_type_name(value)}")


@dataclass(frozen=True)
class _Settings:
    """The top-level keys of a campaign file, checked: what every entry inherits."""

    name: str
    duration: float
    step_length: float
    seeds: list[int]
    out: str | None
    workers: int | None
    flush_steps: int
    sumo_args: tuple[str, ...]
    engine: Any  # EngineConfig
    zenoh: Any  # LiveOptions or None
    forecast: str | None
    run_timeout: float | None


def _positive_int_or_none(data: dict, key: str, default=None):
    value = data.get(key, default)
    if value is not None and (not _is_int(value) or value <= 0):
        raise _Bad((key,), f"expected a positive integer, got {value!r}")
    return value


def _sumo_args(raw: object) -> tuple[str, ...]:
    if isinstance(raw, str):
        try:
            return tuple(shlex.split(raw))
        except ValueError as exc:
            raise _Bad(("sumo_args",), str(exc)) from None
    if isinstance(raw, list) and all(isinstance(a, str) for a in raw):
        return tuple(raw)
    raise _Bad(("sumo_args",), "expected a string or a list of strings")


def _engine(data: dict, source: Path):
    from risknet.config import ConfigError, EngineConfig, config_from_dict, load_config

    if "config" in data and "engine" in data:
        raise _Bad(("engine",), 'give the engine parameters as "config" or as [engine], not both')
    if "config" in data:
        if not isinstance(data["config"], str):
            raise _Bad(("config",), "expected the path of an engine parameter file")
        try:
            return load_config(source.parent / data["config"])
        except ConfigError as exc:
            raise _Bad(("config",), str(exc)) from None
    if "engine" in data:
        if not isinstance(data["engine"], dict):
            raise _Bad(("engine",), f"expected a table, got {_type_name(data['engine'])}")
        try:
            return config_from_dict(data["engine"], source="[engine]")
        except ConfigError as exc:
            raise _Bad(("engine",), str(exc)) from None
    return EngineConfig()


def run_timeout_seconds(value: object) -> float:
    """A run's wall-time limit, checked: seconds, finite and > 0 (ValueError otherwise)."""
    if not _is_number(value) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"expected wall seconds > 0, got {value!r}")
    return float(value)


def _forecast(value: object) -> str | None:
    if value is not None and value not in FORECAST_MODELS:
        raise _Bad(("forecast",), f"expected one of {', '.join(FORECAST_MODELS)}, got {value!r}")
    return value


def _settings(data: dict, source: Path) -> _Settings:
    _check_keys(data, TOP_KEYS, (), "the campaign file")
    name = data.get("name")
    if name is None:
        raise _Bad((), 'missing key "name" (the campaign name)')
    if not isinstance(name, str) or not name.strip() or "\n" in name:
        raise _Bad(("name",), f"expected a non-empty one-line string, got {name!r}")
    duration = _duration(data.get("duration", DEFAULT_DURATION_S), ("duration",))
    step_length = data.get("step_length", DEFAULT_STEP_LENGTH_S)
    if not _is_number(step_length) or not (0 < step_length <= 10):
        raise _Bad(("step_length",), f"expected seconds in (0, 10], got {step_length!r}")
    if "seeds" not in data:
        raise _Bad((), 'missing key "seeds" (e.g. seeds = [1, 2, 3])')
    seeds = _seeds(data["seeds"], ("seeds",))
    out = data.get("out")
    if out is not None and (not isinstance(out, str) or not out):
        raise _Bad(("out",), f"expected a folder path string, got {out!r}")
    if "description" in data and not isinstance(data["description"], str):
        raise _Bad(("description",), f"expected a string, got {_type_name(data['description'])}")
    run_timeout = None
    if "run_timeout" in data:
        try:
            run_timeout = run_timeout_seconds(data["run_timeout"])
        except ValueError as exc:
            raise _Bad(("run_timeout",), str(exc)) from None
    return _Settings(
        name=name.strip(),
        duration=duration,
        step_length=float(step_length),
        seeds=seeds,
        out=out,
        workers=_positive_int_or_none(data, "workers"),
        flush_steps=_positive_int_or_none(data, "flush_steps", DEFAULT_FLUSH_STEPS),
        sumo_args=_sumo_args(data.get("sumo_args", "")),
        engine=_engine(data, source),
        zenoh=_zenoh(data.get("zenoh", False), ("zenoh",)),
        forecast=_forecast(data.get("forecast")),
        run_timeout=run_timeout,
    )


def _sweep_axes(entry: dict, scenario: str, where: tuple) -> list[tuple[str, list]]:
    """Each parameter of an entry with the values it sweeps (a single value: one)."""
    params = entry.get("params", {})
    if not isinstance(params, dict):
        raise _Bad((*where, "params"), f"expected a table, got {_type_name(params)}")
    axes: list[tuple[str, list]] = []
    for key, value in params.items():
        values = value if isinstance(value, list) else [value]
        if not values:
            raise _Bad((*where, "params", key), "empty list: nothing to sweep")
        for k, v in enumerate(values):
            at = (*where, "params", key, *((k,) if isinstance(value, list) else ()))
            if isinstance(v, (list, dict)):
                raise _Bad(at, f"expected a value (or a list of values), got {_type_name(v)}")
            try:  # the value alone; across parameters, per combination below
                sumo_scenarios.coerce_param(scenario, key, v)
            except sumo_scenarios.ScenarioError as exc:
                raise _Bad(at, str(exc)) from None
        axes.append((key, values))
    return axes


def _event_lists(entry: dict, where: tuple) -> list:
    event_lists = entry.get("events", [[]])
    if not isinstance(event_lists, list) or not event_lists:
        raise _Bad((*where, "events"), 'expected a list of event lists, e.g. [[], ["cut_in"]]')
    for k, items in enumerate(event_lists):
        if not isinstance(items, list):
            raise _Bad(
                (*where, "events", k),
                f'expected an event list such as ["cut_in"] or [], got {_type_name(items)} '
                '(events is a list of event lists: [[], ["cut_in"]])',
            )
    return event_lists


def _entry_runs(entry: dict, i: int, top: _Settings, engine_dict: dict):
    """The runs one [[matrix]] entry plans: parameters x event lists x seeds."""
    where = ("matrix", i)
    _check_keys(entry, MATRIX_KEYS, where, "a [[matrix]] entry")
    scenario = entry.get("scenario")
    if scenario is None:
        raise _Bad(where, 'missing key "scenario"')
    if not isinstance(scenario, str):
        raise _Bad((*where, "scenario"), f"expected a string, got {_type_name(scenario)}")
    try:
        sumo_scenarios.resolve_params(scenario, {})
    except sumo_scenarios.ScenarioError as exc:
        raise _Bad((*where, "scenario"), str(exc)) from None
    axes = _sweep_axes(entry, scenario, where)
    event_lists = _event_lists(entry, where)
    seeds = _seeds(entry["seeds"], (*where, "seeds")) if "seeds" in entry else top.seeds
    duration = (
        _duration(entry["duration"], (*where, "duration")) if "duration" in entry else top.duration
    )
    for combo in itertools.product(*(values for _, values in axes)):
        overrides = {key: v for (key, _), v in zip(axes, combo, strict=True)}
        try:
            resolved = sumo_scenarios.resolve_params(scenario, overrides)
        except sumo_scenarios.ScenarioError as exc:
            raise _Bad((*where, "params"), str(exc)) from None
        for k, items in enumerate(event_lists):
            try:
                events = resolve_event_list(scenario, resolved, items, duration)
            except _Bad as bad:
                raise _Bad((*where, "events", k, *bad.path), bad.message) from None
            for seed in seeds:
                run_id = campaign_run_id(
                    top.name, scenario, resolved, events, seed, duration,
                    top.step_length, engine_dict, top.sumo_args,
                )  # fmt: skip
                yield PlannedRun(run_id, scenario, resolved, events, seed, duration, i)


def _parse(data: dict, source: Path) -> Campaign:
    top = _settings(data, source)
    matrix = data.get("matrix")
    if matrix is None:
        raise _Bad((), "no [[matrix]] entry: a campaign needs at least one")
    if not isinstance(matrix, list) or not matrix or not all(isinstance(m, dict) for m in matrix):
        raise _Bad(("matrix",), "expected one or more [[matrix]] tables")
    if top.forecast is not None:  # as RunSpec checks it, but before any run starts
        try:
            check_forecast_params(top.engine.forecast)
        except ValueError as exc:
            raise _Bad(("config" if "config" in data else "engine",), str(exc)) from None
    engine_dict = top.engine.to_dict()
    if top.forecast is None:  # run ids of campaigns without forecasts stay as they were
        engine_dict.pop("forecast", None)
    else:
        engine_dict["forecast_model"] = top.forecast
    runs: list[PlannedRun] = []
    seen: set[str] = set()
    duplicates = 0
    for i, entry in enumerate(matrix):
        for run in _entry_runs(entry, i, top, engine_dict):
            if run.run_id in seen:
                duplicates += 1
            else:
                seen.add(run.run_id)
                runs.append(run)
    return Campaign(
        name=top.name,
        source=source,
        step_length=top.step_length,
        runs=runs,
        out=top.out,
        workers=top.workers,
        sumo_args=top.sumo_args,
        engine=top.engine,
        flush_steps=top.flush_steps,
        zenoh=top.zenoh,
        forecast=top.forecast,
        run_timeout=top.run_timeout,
        duplicates=duplicates,
    )


def load_campaign(path: str | Path) -> Campaign:
    """Read and check a campaign file; raises :class:`CampaignError` (one line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CampaignError(f"{path}: no such campaign file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CampaignError(f"{path}: cannot read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc)
        m = re.search(r"\(at line (\d+), column (\d+)\)", message)
        if m:
            message = message[: m.start()].strip()
            raise CampaignError(f"{path}:{m.group(1)}: not valid TOML: {message}") from None
        raise CampaignError(f"{path}: not valid TOML: {message}") from None
    try:
        return _parse(data, path)
    except _Bad as bad:
        line = _Source(text).line_of(bad.path)
        raise CampaignError(f"{path}:{line}: {_key_path(bad.path)}: {bad.message}") from None
