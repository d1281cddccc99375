"""Headless campaigns: a TOML matrix of scenarios x event lists x seeds, run on a
local process pool (default) or on Ray, into one dataset, resumable.

``risknet campaign FILE.toml [--workers N] [--engine local|ray] [--out DIR]
[--address RAY_ADDRESS] [--force] [--dry-run]``.

- The file is checked completely before anything runs: an unknown key, a bad
  type, an unknown scenario, parameter or event is one line naming the file,
  the line and the key (:class:`CampaignError`, exit code 2).
- Every run gets a deterministic id, ``<scenario>-s<seed>-<hash8>``, from the
  campaign name, the scenario, its resolved parameters, the resolved events,
  the seed, the duration, the step length, the engine parameters and the
  extra SUMO options. Running the same campaign again into the same root
  skips the runs whose row in ``runs.parquet`` says ``completed`` and redoes
  the others (``--force`` redoes all), after removing whatever a previous
  attempt left of them (their partitions in every table and ``_inputs/R``).
- ``local``: one fresh ``spawn``-ed process per run (libsumo holds one
  simulation per process), at most ``--workers`` at once. The parent watches
  each process: a run that raises, or whose process dies (segfault,
  SIGKILL), is marked ``failed`` with the reason and the campaign goes on.
- ``ray``: each run is a Ray task with ``max_calls=1`` (a fresh worker process
  per run) and ``max_retries=0``; ``--address`` points it at a cluster, whose
  nodes must see the dataset root at the same path (shared storage).
- Zenoh publishing is off in campaign runs unless the file asks for it
  (``zenoh = true`` or ``zenoh = { connect = ["tcp/HOST:PORT"] }``).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import itertools
import json
import os
import re
import shlex
import signal
import sys
import time
import tomllib
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import sumo_scenarios

DEFAULT_OUT = "risknet-data"
DEFAULT_DURATION = 60.0
DEFAULT_STEP_LENGTH = 0.1
DEFAULT_FLUSH_STEPS = 200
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
                break
            pos = found
        return pos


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
    duplicates: int = 0  # matrix points that expanded to a run already planned

    def spec(self, run: PlannedRun, root: Path):
        from bridge.run import RunSpec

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
        seeds = list(range(start, start + count))
    else:
        raise _Bad(
            path,
            f"expected an integer, a list of integers or {{start, count}}, got {_type_name(value)}",
        )
    if any(s < 0 for s in seeds):
        raise _Bad(path, "seeds must be >= 0")
    dupes = sorted({s for s in seeds if seeds.count(s) > 1})
    if dupes:
        raise _Bad(path, f"seed {dupes[0]} listed twice")
    return seeds


def resolve_event_list(scenario: str, params: Mapping, items: Sequence) -> tuple:
    """One event list of a campaign, validated and resolved.

    The single place where campaign events meet the event catalogue: it
    hands each item (``"KIND[:p=v,...]"`` like ``--event``, or a table
    ``{kind = "...", p = v}``) to :func:`bridge.events.resolve_events`, which
    raises :class:`bridge.events.EventError`. Raises ``_Bad`` with the item's
    index.
    """
    from bridge.events import EventError, resolve_events

    out = []
    for k, item in enumerate(items):
        if isinstance(item, dict):
            kind = item.get("kind")
            if not isinstance(kind, str):
                raise _Bad((k,), 'an event table needs kind = "KIND"')
            item = {"kind": kind, "params": {p: v for p, v in item.items() if p != "kind"}}
        elif not isinstance(item, str):
            raise _Bad(
                (k,),
                f'expected an event "KIND[:param=value,...]" or a table, got {_type_name(item)}',
            )
        try:
            out.extend(resolve_events(scenario, params, [item]))
        except EventError as exc:
            raise _Bad((k,), str(exc)) from None
    return tuple(out)


def _zenoh(value: object, path: tuple):
    from bridge import live

    if value is False:
        return None
    if value is True:
        return live.LiveOptions(enabled=True)
    if isinstance(value, dict):
        _check_keys(value, ZENOH_KEYS, path, "zenoh")
        connect = value.get("connect", [])
        if not isinstance(connect, list) or not all(isinstance(c, str) for c in connect):
            raise _Bad((*path, "connect"), "expected a list of endpoint strings")
        try:
            live.check_endpoints("connect", connect)
        except live.ZenohConfigError as exc:
            raise _Bad((*path, "connect"), str(exc)) from None
        return live.LiveOptions(enabled=True, connect=tuple(connect))
    raise _Bad(path, f"expected true, false or {{connect = [...]}}, got {_type_name(value)}")


def _parse(data: dict, source: Path) -> Campaign:
    from risknet.config import ConfigError, EngineConfig, config_from_dict, load_config

    _check_keys(data, TOP_KEYS, (), "the campaign file")
    name = data.get("name")
    if name is None:
        raise _Bad((), 'missing key "name" (the campaign name)')
    if not isinstance(name, str) or not name.strip() or "\n" in name:
        raise _Bad(("name",), f"expected a non-empty one-line string, got {name!r}")
    duration = _duration(data.get("duration", DEFAULT_DURATION), ("duration",))
    step_length = data.get("step_length", DEFAULT_STEP_LENGTH)
    if not _is_number(step_length) or not (0 < step_length <= 10):
        raise _Bad(("step_length",), f"expected seconds in (0, 10], got {step_length!r}")
    step_length = float(step_length)
    if "seeds" not in data:
        raise _Bad((), 'missing key "seeds" (e.g. seeds = [1, 2, 3])')
    seeds = _seeds(data["seeds"], ("seeds",))
    out = data.get("out")
    if out is not None and (not isinstance(out, str) or not out):
        raise _Bad(("out",), f"expected a folder path string, got {out!r}")
    workers = data.get("workers")
    if workers is not None and (not _is_int(workers) or workers <= 0):
        raise _Bad(("workers",), f"expected a positive integer, got {workers!r}")
    flush_steps = data.get("flush_steps", DEFAULT_FLUSH_STEPS)
    if not _is_int(flush_steps) or flush_steps <= 0:
        raise _Bad(("flush_steps",), f"expected a positive integer, got {flush_steps!r}")
    raw_args = data.get("sumo_args", "")
    if isinstance(raw_args, str):
        try:
            sumo_args = tuple(shlex.split(raw_args))
        except ValueError as exc:
            raise _Bad(("sumo_args",), str(exc)) from None
    elif isinstance(raw_args, list) and all(isinstance(a, str) for a in raw_args):
        sumo_args = tuple(raw_args)
    else:
        raise _Bad(("sumo_args",), "expected a string or a list of strings")
    if "config" in data and "engine" in data:
        raise _Bad(("engine",), 'give the engine parameters as "config" or as [engine], not both')
    engine = EngineConfig()
    if "config" in data:
        if not isinstance(data["config"], str):
            raise _Bad(("config",), "expected the path of an engine parameter file")
        try:
            engine = load_config(source.parent / data["config"])
        except ConfigError as exc:
            raise _Bad(("config",), str(exc)) from None
    if "engine" in data:
        if not isinstance(data["engine"], dict):
            raise _Bad(("engine",), f"expected a table, got {_type_name(data['engine'])}")
        try:
            engine = config_from_dict(data["engine"], source="[engine]")
        except ConfigError as exc:
            raise _Bad(("engine",), str(exc)) from None
    zenoh = _zenoh(data.get("zenoh", False), ("zenoh",))

    matrix = data.get("matrix")
    if matrix is None:
        raise _Bad((), "no [[matrix]] entry: a campaign needs at least one")
    if not isinstance(matrix, list) or not matrix or not all(isinstance(m, dict) for m in matrix):
        raise _Bad(("matrix",), "expected one or more [[matrix]] tables")
    engine_dict = engine.to_dict()
    runs: list[PlannedRun] = []
    seen: set[str] = set()
    duplicates = 0
    for i, entry in enumerate(matrix):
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
                try:
                    sumo_scenarios.resolve_params(scenario, {key: v})
                except sumo_scenarios.ScenarioError as exc:
                    raise _Bad(at, str(exc)) from None
            axes.append((key, values))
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
        entry_seeds = _seeds(entry["seeds"], (*where, "seeds")) if "seeds" in entry else seeds
        entry_duration = (
            _duration(entry["duration"], (*where, "duration")) if "duration" in entry else duration
        )
        for combo in itertools.product(*(values for _, values in axes)):
            overrides = {key: v for (key, _), v in zip(axes, combo, strict=True)}
            try:
                resolved = sumo_scenarios.resolve_params(scenario, overrides)
            except sumo_scenarios.ScenarioError as exc:
                raise _Bad((*where, "params"), str(exc)) from None
            for k, items in enumerate(event_lists):
                try:
                    events = resolve_event_list(scenario, resolved, items)
                except _Bad as bad:
                    raise _Bad((*where, "events", k, *bad.path), bad.message) from None
                for seed in entry_seeds:
                    run_id = campaign_run_id(
                        name,
                        scenario,
                        resolved,
                        events,
                        seed,
                        entry_duration,
                        step_length,
                        engine_dict,
                        sumo_args,
                    )
                    if run_id in seen:
                        duplicates += 1
                        continue
                    seen.add(run_id)
                    runs.append(
                        PlannedRun(run_id, scenario, resolved, events, seed, entry_duration, i)
                    )
    return Campaign(
        name=name.strip(),
        source=source,
        step_length=step_length,
        runs=runs,
        out=out,
        workers=workers,
        sumo_args=sumo_args,
        engine=engine,
        flush_steps=flush_steps,
        zenoh=zenoh,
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


# -- running one task (in a worker process, local or Ray) ----------------------------------
@dataclass(frozen=True)
class RunTask:
    """What a worker process needs for one run (picklable)."""

    spec: Any  # bridge.run.RunSpec
    flush_steps: int = DEFAULT_FLUSH_STEPS
    zenoh: Any = None  # bridge.live.LiveOptions, or None
    env: tuple[tuple[str, str], ...] = ()


def clear_run(root: str | Path, scenario: str, run_id: str) -> list[Path]:
    """Remove what an earlier attempt of ``run_id`` left: its partition in every table
    and its ``_inputs`` folder (the Parquet sink refuses an existing partition)."""
    import shutil

    from bridge.run import INPUTS_DIR

    root = Path(root)
    removed = []
    if not root.is_dir():
        return removed
    for table in sorted(root.iterdir()):
        if not table.is_dir() or table.name.startswith("."):
            continue
        target = (
            table / run_id
            if table.name == INPUTS_DIR
            else table / f"scenario={scenario}" / f"run={run_id}"
        )
        if target.exists():
            shutil.rmtree(target)
            removed.append(target)
    return removed


def run_task(task: RunTask, report: Callable[[float], None] | None = None) -> dict:
    """Run one campaign run in this process; never raises (the error is in the result)."""
    from bridge.allocator import retain_freed_heap
    from bridge.runs import this_worker

    for key, value in task.env:
        os.environ[key] = value
    retain_freed_heap()  # as the risknet command does (bridge/allocator.py)
    spec = task.spec
    started = time.perf_counter()
    result: dict[str, Any] = {"run_id": spec.run_id, "worker": this_worker()}
    bus = None
    try:
        clear_run(spec.out, spec.scenario, spec.run_id)
        from bridge.run import execute_run

        sinks: tuple = ()
        if task.zenoh is not None:
            from bridge import live

            bus = live.open_bus(task.zenoh)
            sinks = (live.zenoh_sink_factory(bus, task.zenoh),)
        on_step = None
        if report is not None:

            def on_step(sim_time: float, agents: int, pairs: int) -> None:
                report(sim_time)

        summary = execute_run(
            spec, on_step=on_step, sinks=sinks, writer_options={"flush_steps": task.flush_steps}
        )
        result.update(status=summary.status, error=None)
    except KeyboardInterrupt:
        result.update(status="interrupted", error="interrupted")
    except BaseException as exc:  # a failed run must not take the campaign down
        text = " ".join(str(exc).split())
        result.update(status="failed", error=f"{type(exc).__name__}: {text}"[:2000])
    finally:
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.close()
    result["wall_s"] = time.perf_counter() - started
    return result


def _worker_main(conn) -> None:  # the loop of a spawned local worker process
    """Run the tasks the parent sends, one SUMO session at a time, until told to stop.

    After a run that did not complete the process exits, so the next run gets
    a fresh process (libsumo's state after an error is not trusted).
    """
    last = [0.0]
    current: list[str] = [""]

    def report(sim_time: float) -> None:
        now = time.monotonic()
        if now - last[0] >= 0.25:
            last[0] = now
            with contextlib.suppress(OSError):
                conn.send(("step", current[0], sim_time))

    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            return
        if task is None:
            return
        current[0] = task.spec.run_id
        result = run_task(task, report)
        try:
            conn.send(("done", task.spec.run_id, result))
        except OSError:
            return
        if result["status"] != "completed":
            sys.exit(1)


def _death_reason(pid: int | None, exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"worker process {pid} died: killed by {name} (exit code {exitcode})"
    return f"worker process {pid} exited with code {exitcode} before reporting a result"


# -- engines ------------------------------------------------------------------------------
class _Engine:
    """Callbacks the engines call: started(task, worker), step(run_id, sim_time),
    finished(task, result)."""

    def __init__(self, started, step, finished) -> None:
        self.started, self.step, self.finished = started, step, finished


@dataclass
class _Worker:
    proc: Any
    conn: Any
    task: RunTask | None = None
    result: dict | None = None


def _run_local(tasks: Sequence[RunTask], workers: int, cb: _Engine) -> None:
    """A pool of ``workers`` spawned processes; each runs one run at a time and is
    reused for the next, and a process that dies is replaced by a fresh one."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    pending = deque(tasks)
    pool: dict[int, _Worker] = {}  # sentinel -> worker

    def spawn() -> None:
        parent_end, child_end = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker_main, args=(child_end,), name="risknet-campaign-worker")
        proc.start()
        child_end.close()
        pool[proc.sentinel] = _Worker(proc, parent_end)

    def assign(worker: _Worker) -> None:
        if pending:
            worker.task, worker.result = pending.popleft(), None
            worker.conn.send(worker.task)
            cb.started(worker.task, worker.proc.pid)
        else:
            worker.task = None
            with contextlib.suppress(OSError):
                worker.conn.send(None)

    def drain(worker: _Worker) -> None:
        try:
            while worker.conn.poll():
                kind, run_id, value = worker.conn.recv()
                if worker.task is None or run_id != worker.task.spec.run_id:
                    continue
                if kind == "step":
                    cb.step(run_id, value)
                else:
                    task, worker.task = worker.task, None
                    cb.finished(task, value)
                    if value["status"] == "completed":
                        assign(worker)
        except (EOFError, OSError):
            pass

    try:
        for _ in range(min(workers, len(pending))):
            spawn()
        for worker in list(pool.values()):
            assign(worker)
        while pool:
            by_conn = {w.conn: w for w in pool.values()}
            ready = wait([*pool, *by_conn], timeout=0.5)
            for obj in ready:
                if obj in by_conn:
                    drain(by_conn[obj])
            for obj in ready:
                if obj not in pool:
                    continue
                worker = pool.pop(obj)
                drain(worker)
                worker.proc.join()
                worker.conn.close()
                if worker.task is not None:  # it died during a run
                    cb.finished(
                        worker.task,
                        {
                            "run_id": worker.task.spec.run_id,
                            "status": "failed",
                            "error": _death_reason(worker.proc.pid, worker.proc.exitcode),
                            "died": True,
                            "worker_pid": worker.proc.pid,
                        },
                    )
                if pending and len(pool) < workers:
                    spawn()
                    assign(list(pool.values())[-1])
    except BaseException:
        # Ctrl-C or an error of our own: stop the runs in flight, record them as interrupted.
        pending.clear()
        for worker in pool.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(worker.proc.pid, signal.SIGINT)
        deadline = time.monotonic() + 10
        for worker in pool.values():
            worker.proc.join(max(0.0, deadline - time.monotonic()))
            if worker.proc.is_alive():
                worker.proc.kill()
                worker.proc.join()
            drain(worker)
            if worker.task is not None:
                cb.finished(
                    worker.task,
                    {
                        "run_id": worker.task.spec.run_id,
                        "status": "interrupted",
                        "error": "campaign interrupted",
                        "died": True,
                        "worker_pid": worker.proc.pid,
                    },
                )
        raise


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _run_ray(tasks: Sequence[RunTask], workers: int | None, address: str | None, cb: _Engine):
    import logging

    try:
        import ray
    except ImportError:
        raise CampaignError(
            "--engine ray needs Ray: pip install 'risknet[ray]' (or pip install ray)"
        ) from None
    from ray.exceptions import RayError

    started_here = not ray.is_initialized()
    if started_here:
        options: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
        if address:
            ray.init(address=address, **options)
        else:
            os.environ.setdefault("RAY_AUTH_MODE", "disabled")
            ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False, **options)
    try:
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(run_task)
        pending = deque(tasks)
        active: dict[Any, RunTask] = {}
        try:
            while pending or active:
                while pending and len(active) < workers:
                    task = pending.popleft()
                    active[remote.remote(task)] = task
                    cb.started(task, None)
                ready, _ = ray.wait(list(active), num_returns=1, timeout=0.5)
                for ref in ready:
                    task = active.pop(ref)
                    try:
                        result = ray.get(ref)
                    except RayError as exc:
                        first = next((ln for ln in str(exc).splitlines() if ln.strip()), "")
                        result = {
                            "run_id": task.spec.run_id,
                            "status": "failed",
                            "error": f"{type(exc).__name__}: {first.strip()}"[:2000],
                            "died": True,
                        }
                    cb.finished(task, result)
        except BaseException:
            for ref, task in active.items():
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
                cb.finished(
                    task,
                    {
                        "run_id": task.spec.run_id,
                        "status": "interrupted",
                        "error": "campaign interrupted",
                        "died": True,
                    },
                )
            raise
    finally:
        if started_here:
            ray.shutdown()


# -- the campaign run ---------------------------------------------------------------------
@dataclass
class CampaignResult:
    campaign: Campaign
    root: Path
    engine: str
    workers: int
    skipped: list[str]  # completed before, not redone
    ran: list[str]
    rows: dict[str, dict]  # run_id -> its runs.parquet row (every run of the campaign)
    wall_s: float
    events: dict[str, dict] = field(default_factory=dict)  # per event kind

    def status_of(self, run_id: str) -> str:
        row = self.rows.get(run_id)
        return row["status"] if row else "missing"

    @property
    def failed(self) -> list[str]:
        return [r.run_id for r in self.campaign.runs if self.status_of(r.run_id) != "completed"]

    @property
    def completed(self) -> list[str]:
        return [r.run_id for r in self.campaign.runs if self.status_of(r.run_id) == "completed"]

    def totals(self) -> dict[str, float]:
        done = [self.rows[r] for r in self.completed]

        def total(key: str) -> float:
            return sum((row.get(key) or 0) for row in done)

        return {
            "sim_time_s": total("sim_time_s"),
            "agent_steps": int(total("agent_steps")),
            "pairs_scored": int(total("pairs_scored")),
            "collisions": int(total("collisions")),
            "run_wall_s": total("wall_time_s"),
        }


def _row_status(root: Path) -> dict[str, dict]:
    from bridge.runs import read_runs

    return {row["run_id"]: row for row in read_runs(root).to_pylist()}


def _settle(root: Path, task: RunTask, result: dict) -> None:
    """Make the run's row tell what happened when the worker could not (died, failed early)."""
    from bridge.events import events_json
    from bridge.runs import RunRecord, upsert_run

    if result["status"] == "completed":
        return
    spec = task.spec
    row = _row_status(root).get(spec.run_id)
    if row is not None and row["status"] == "completed":
        return  # its data is all there; the worker died after the last write
    if row is not None and row["status"] != "running" and not result.get("died"):
        return  # the run recorded its own end (failed with its error, or interrupted)
    now = datetime.now(UTC).isoformat(timespec="seconds")
    names = {f.name for f in fields(RunRecord)}
    if row is not None:
        record = RunRecord(**{k: v for k, v in row.items() if k in names and v is not None})
    else:
        record = RunRecord(
            run_id=spec.run_id,
            scenario=spec.scenario,
            params=json.dumps(spec.params, sort_keys=True),
            seed=spec.seed,
            events=events_json(tuple(spec.events)),
            duration_s=spec.duration,
            step_length_s=spec.step_length,
            status="failed",
            started_at=now,
            campaign=spec.campaign,
            sumo_args=" ".join(spec.sumo_args),
        )
        record.worker = result.get("worker") or ""
    if result.get("worker_pid") and (row is None or not row.get("worker")):
        record.worker = f"{os.uname().nodename}:{result['worker_pid']}"
    record.status = "interrupted" if result["status"] == "interrupted" else "failed"
    record.error = result.get("error") or "failed"
    if result.get("died") and row is not None and row["status"] == "failed" and row["error"]:
        # the run wrote its own end before its process exited (a SUMO error inside
        # a GIL-free step ends the process, bridge/nogil_step.py): keep its words
        record.error = f"{row['error']}; {record.error}"
    record.finished_at = now
    if record.wall_time_s is None and result.get("wall_s") is not None:
        record.wall_time_s = result["wall_s"]
    upsert_run(root, record)


@contextlib.contextmanager
def _campaign_lock(root: Path, name: str):
    root.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256(name.encode()).hexdigest()[:8]
    with open(root / f".campaign-{digest}.lock", "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CampaignError(
                f"campaign {name!r} is already running into {root} (another risknet process)"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def plan(campaign: Campaign, root: Path, force: bool = False) -> tuple[list, list]:
    """(runs to do, run ids skipped because they completed before)."""
    rows = _row_status(root) if (root / "runs.parquet").exists() else {}
    todo, skipped = [], []
    for run in campaign.runs:
        row = rows.get(run.run_id)
        if not force and row is not None and row["status"] == "completed":
            skipped.append(run.run_id)
        else:
            todo.append(run)
    return todo, skipped


def run_campaign(
    campaign: Campaign,
    root: str | Path | None = None,
    *,
    workers: int | None = None,
    engine: str = "local",
    address: str | None = None,
    force: bool = False,
    console=None,
    progress: bool = True,
) -> CampaignResult:
    """Run every run of ``campaign`` that has not completed into ``root``; never raises
    for a failed run (see :attr:`CampaignResult.failed`)."""
    if engine not in ("local", "ray"):
        raise CampaignError(f"unknown engine {engine!r}; allowed: local, ray")
    root = Path(root or campaign.out or DEFAULT_OUT).resolve()
    started = time.perf_counter()
    with _campaign_lock(root, campaign.name):
        todo, skipped = plan(campaign, root, force)
        if engine == "local" or address is None:
            n_workers = workers or campaign.workers or default_workers()
        else:
            n_workers = workers or campaign.workers  # None: the cluster's CPUs
        if n_workers is not None:
            n_workers = max(1, min(n_workers, len(todo) or 1))
        env = tuple((k, os.environ[k]) for k in ("RISKNET_CACHE",) if k in os.environ)
        tasks = [
            RunTask(campaign.spec(run, root), campaign.flush_steps, campaign.zenoh, env)
            for run in todo
        ]
        bar = _Bar(console, progress, campaign.name, tasks, len(skipped))
        try:

            def finished(task: RunTask, result: dict) -> None:
                _settle(root, task, result)
                bar.finished(task, result)

            callbacks = _Engine(bar.started, bar.step, finished)
            if tasks:
                if engine == "local":
                    _run_local(tasks, n_workers, callbacks)
                else:
                    _run_ray(tasks, n_workers, address, callbacks)
        finally:
            bar.close()
        rows = _row_status(root)
        ids = {r.run_id for r in campaign.runs}
        result = CampaignResult(
            campaign=campaign,
            root=root,
            engine=engine,
            workers=n_workers or 0,
            skipped=skipped,
            ran=[t.spec.run_id for t in tasks],
            rows={k: v for k, v in rows.items() if k in ids},
            wall_s=time.perf_counter() - started,
        )
        result.events = event_stats(root, campaign, result.rows)
        return result


class _Bar:
    """One progress bar for the whole campaign: simulated seconds of the runs to do,
    runs done / failed / running, ETA."""

    def __init__(self, console, enabled: bool, name: str, tasks, skipped: int) -> None:
        self.total = sum(t.spec.duration for t in tasks)
        self.n = len(tasks)
        self.done = self.failed = 0
        self.sim: dict[str, float] = {}
        self.finished_sim = 0.0
        self.progress = None
        if not enabled or not tasks:
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        self.progress = Progress(
            TextColumn("[bold]campaign {task.description}"),
            BarColumn(),
            TextColumn("{task.fields[done]}/{task.fields[n]} runs done"),
            TextColumn("{task.fields[failed]} failed"),
            TextColumn("{task.fields[running]} running"),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        )
        self.progress.start()
        self.task = self.progress.add_task(
            name, total=self.total or 1, done=0, failed=0, running=0, n=self.n
        )

    def _update(self) -> None:
        if self.progress is None:
            return
        self.progress.update(
            self.task,
            completed=self.finished_sim + sum(self.sim.values()),
            done=self.done,
            failed=self.failed,
            running=len(self.sim),
        )

    def started(self, task, worker) -> None:
        self.sim[task.spec.run_id] = 0.0
        self._update()

    def step(self, run_id: str, sim_time: float) -> None:
        if run_id in self.sim:
            self.sim[run_id] = sim_time
            self._update()

    def finished(self, task, result: dict) -> None:
        self.sim.pop(task.spec.run_id, None)
        self.finished_sim += task.spec.duration
        if result.get("status") == "completed":
            self.done += 1
        else:
            self.failed += 1
        self._update()

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


def event_stats(root: Path, campaign: Campaign, rows: Mapping[str, dict]) -> dict[str, dict]:
    """Per event kind ("(none)" for runs without events), over the completed runs:
    runs, SUMO collisions in them, and from the events table: events fired,
    conflicts (fired with actor-target TTC < CONFLICT_TTC_S or contact) and
    actor-target collisions."""
    import pyarrow.parquet as pq

    stats: dict[str, dict] = {}

    def entry(kind: str) -> dict:
        return stats.setdefault(
            kind,
            {"runs": 0, "collisions": 0, "fired": 0, "conflicts": 0, "event_collisions": 0},
        )

    for run in campaign.runs:
        row = rows.get(run.run_id)
        if row is None or row["status"] != "completed":
            continue
        kinds = sorted({e.kind for e in run.events}) or ["(none)"]
        for kind in kinds:
            e = entry(kind)
            e["runs"] += 1
            e["collisions"] += int(row.get("collisions") or 0)
        folder = root / "events" / f"scenario={run.scenario}" / f"run={run.run_id}"
        for part in sorted(folder.glob("part-*.parquet")) if folder.is_dir() else []:
            table = pq.read_table(part, columns=["kind", "status", "min_ttc", "collision"])
            for ev in table.to_pylist():
                e = entry(ev["kind"])
                if ev["status"] != "fired":
                    continue
                e["fired"] += 1
                ttc = ev["min_ttc"]
                if ev["collision"] or (ttc is not None and ttc < CONFLICT_TTC_S):
                    e["conflicts"] += 1
                if ev["collision"]:
                    e["event_collisions"] += 1
    return dict(sorted(stats.items(), key=lambda kv: (kv[0] != "(none)", kv[0])))


# -- the command --------------------------------------------------------------------------


def add_campaign_arguments(p: argparse.ArgumentParser) -> None:
    from bridge.cli import positive_int

    p.add_argument("file", metavar="FILE.toml", help="the campaign file (see README, Campaigns)")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="runs at once (default: the file's workers, else the CPU count; "
        "with --address: the cluster's CPUs)",
    )
    p.add_argument(
        "--engine",
        choices=("local", "ray"),
        default="local",
        help="local: a process pool on this machine (default); ray: Ray tasks "
        "(pip install 'risknet[ray]')",
    )
    p.add_argument(
        "--out", default=None, help=f"dataset root (default: the file's out, else {DEFAULT_OUT})"
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="RAY_ADDRESS",
        help="a Ray cluster to run on, e.g. auto or HOST:6379 (with --engine ray; "
        "default: a local Ray instance)",
    )
    p.add_argument("--force", action="store_true", help="redo every run, completed or not")
    p.add_argument("--dry-run", action="store_true", help="list the runs and what would run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _params_label(run: PlannedRun, defaults: Mapping) -> str:
    changed = {k: v for k, v in run.params.items() if defaults.get(k) != v}
    return ", ".join(f"{k}={v}" for k, v in changed.items()) or "defaults"


def cmd_campaign(args: argparse.Namespace) -> int:
    from bridge.cli import UserError, _console, check_writable_dir

    if args.address and args.engine != "ray":
        raise UserError("--address is for --engine ray")
    try:
        campaign = load_campaign(args.file)
    except CampaignError as exc:
        raise UserError(str(exc)) from None
    root = Path(args.out or campaign.out or DEFAULT_OUT)
    out = _console(sys.stdout)
    if args.dry_run:
        todo, skipped = plan(campaign, root, args.force) if root.is_dir() else (campaign.runs, [])
        todo_ids = {r.run_id for r in todo}
        from rich.table import Table

        title = f"campaign {campaign.name}: {len(campaign.runs)} runs"
        table = Table(title=title, title_justify="left")
        for col in ("run", "scenario", "params", "events", "seed", "sim s", "action"):
            table.add_column(col)
        for run in campaign.runs:
            defaults = sumo_scenarios.resolve_params(run.scenario, {})
            table.add_row(
                run.run_id,
                run.scenario,
                _params_label(run, defaults),
                run.events_label,
                str(run.seed),
                f"{run.duration:g}",
                "run" if run.run_id in todo_ids else "skip (completed)",
            )
        out.print(table)
        out.print(f"{len(todo)} to run, {len(skipped)} already completed in {root}")
        return 0
    check_writable_dir(root)
    if args.engine == "ray" and not ray_available():
        raise UserError("--engine ray needs Ray: pip install 'risknet[ray]' (or pip install ray)")
    todo, skipped = plan(campaign, root, args.force) if root.is_dir() else (campaign.runs, [])
    where = "local" if args.engine == "local" else f"Ray at {args.address or 'a local instance'}"
    workers = args.workers or campaign.workers
    if workers is None and not args.address:
        workers = default_workers()
    if not todo:
        doing = "nothing to run"
    elif workers:
        n = min(workers, len(todo))
        doing = f"{len(todo)} to run on {n} worker{'s' if n > 1 else ''} ({where})"
    else:
        doing = f"{len(todo)} to run on the cluster's CPUs ({where})"
    out.print(
        f"campaign {campaign.name}: {len(campaign.runs)} runs, {len(skipped)} already completed, "
        f"{doing} -> {root}"
    )
    try:
        result = run_campaign(
            campaign,
            root,
            workers=args.workers,
            engine=args.engine,
            address=args.address,
            force=args.force,
            console=_console(),
            progress=not args.no_progress,
        )
    except CampaignError as exc:
        raise UserError(str(exc)) from None
    print_summary(out, result)
    return 1 if result.failed else 0


def print_summary(console, result: CampaignResult) -> None:
    from rich.table import Table

    c = result.campaign
    t = result.totals()
    failed = result.failed
    plural = "" if result.workers == 1 else "s"
    console.print(
        f"campaign {c.name}: {len(c.runs)} runs, {len(result.completed)} completed, "
        f"{len(failed)} failed or unfinished; this time ran {len(result.ran)}, skipped "
        f"{len(result.skipped)} already completed; {result.wall_s:.1f} s wall "
        f"({result.engine}, {result.workers or 'cluster'} worker{plural})"
    )
    console.print(
        f"completed runs: simulated {t['sim_time_s']:,.0f} s, agent-steps "
        f"{t['agent_steps']:,}, pairs scored {t['pairs_scored']:,}, SUMO collisions "
        f"{t['collisions']:,}"
    )
    if result.events:
        table = Table(title="Per event kind (completed runs)", title_justify="left")
        for col in (
            "event",
            "runs",
            "fired",
            f"conflicts (TTC<{CONFLICT_TTC_S:g}s or contact)",
            "actor-target collisions",
            "all collisions in runs",
        ):
            table.add_column(col)
        for kind, s in result.events.items():
            none = kind == "(none)"
            table.add_row(
                kind,
                str(s["runs"]),
                "-" if none else str(s["fired"]),
                "-" if none else str(s["conflicts"]),
                "-" if none else str(s["event_collisions"]),
                str(s["collisions"]),
            )
        console.print(table)
    if failed:
        console.print("Failed or unfinished runs (rerun the same command to redo them):")
        for run_id in failed:
            row = result.rows.get(run_id) or {}
            console.print(f"  {run_id}: {row.get('status', 'missing')}: {row.get('error') or ''}")
    root = result.root
    console.print(f"Data: {root}  (runs.parquet, agents/, pairs/, collisions/, events/)")
    console.print(
        'Query it: duckdb -c "SELECT run_id, scenario, events, status, collisions FROM '
        f"read_parquet('{root}/runs.parquet') WHERE campaign = '{c.name}'\""
    )


__all__ = [
    "CONFLICT_TTC_S",
    "Campaign",
    "CampaignError",
    "CampaignResult",
    "PlannedRun",
    "RunTask",
    "add_campaign_arguments",
    "campaign_run_id",
    "clear_run",
    "cmd_campaign",
    "event_stats",
    "load_campaign",
    "plan",
    "print_summary",
    "resolve_event_list",
    "run_campaign",
    "run_task",
]
