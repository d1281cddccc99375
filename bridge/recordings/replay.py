"""Replay a recording: every frame scored by the same engine, into the same dataset.

The run gets a row in ``runs.parquet`` (``scenario`` = ``replay-<format>``, ``seed``
= the recording number, ``params`` naming the source), and the Parquet sink
writes ``agents``, ``pairs`` and, at the end, ``encounters``, exactly as for a
SUMO run (``bridge.store``). Further sinks (the Zenoh sink) get every step too.
With ``realtime`` the loop waits so that recording time keeps pace with the wall
clock, for live consumers; otherwise it runs as fast as it scores.
"""

from __future__ import annotations

import json
import secrets
import time as wallclock
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

import numpy as np

from bridge.recordings.drone import read_drone
from bridge.recordings.errors import RecordingError
from bridge.recordings.highd import read_highd
from bridge.recordings.recording import Recording, frame_stride, frames, has_frames
from bridge.store.layout import DEFAULT_FLUSH_STEPS, check_run_id
from bridge.store.runs import RunRecord, stored_run, upsert_run
from bridge.store.sinks import ParquetSink, Sink, close_run, failure_text
from risknet.config import EngineConfig
from risknet.engine import score_frame
from risknet.frame import AgentKind, Frame


@dataclass(frozen=True)
class ReplayStep:
    """What a sink gets besides the scores (the shape of a SUMO run's StepState)."""

    frame: Frame
    collisions: tuple = ()
    forecast: object | None = None


@dataclass(frozen=True)
class ReplaySpec:
    recording: Recording
    out: Path
    run_id: str
    engine: EngineConfig = field(default_factory=EngineConfig)
    start_s: float | None = None
    end_s: float | None = None
    step_length: float | None = None  # None: every frame
    realtime: bool = False
    flush_steps: int = DEFAULT_FLUSH_STEPS

    def __post_init__(self) -> None:
        check_run_id(self.run_id)  # as RunSpec does: a folder and a Zenoh key chunk

    @property
    def scenario(self) -> str:
        return f"replay-{self.recording.dataset}"


def read_recording(path, fmt: str, recording: int | None = None) -> tuple[Recording, dict | None]:
    """The recording in format ``fmt`` (``formats.REPLAY_FORMATS``) at ``path``, and highD's
    own per-row measures (``highd.read_highd``; None for the other formats)."""
    if fmt == "highd":
        return read_highd(path, recording)
    return read_drone(path, fmt, recording), None


def new_replay_id(recording: Recording) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
    tag = f"r{recording.recording_id:02d}"
    return f"replay-{recording.dataset}-{tag}-{stamp}-{secrets.token_hex(3)}"


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return ""


def _window_end(spec: ReplaySpec) -> float:
    """[s] the end of the replayed window: the last frame's time, or --to before it."""
    last = float(spec.recording.time_of(int(spec.recording.frame.max())))
    return last if spec.end_s is None else min(last, spec.end_s)


def _first_record(spec: ReplaySpec, step_length: float, first: Frame) -> RunRecord:
    rec = spec.recording
    params = {
        "format": rec.dataset,
        "recording": rec.recording_id,
        "source": rec.source.get("tracks", ""),
        "from_s": spec.start_s,
        "to_s": spec.end_s,
        "frame_rate_hz": rec.frame_rate,
    }
    return RunRecord(
        run_id=spec.run_id,
        scenario=spec.scenario,
        params=json.dumps(params, sort_keys=True),
        seed=rec.recording_id,
        events="[]",
        duration_s=_window_end(spec) - first.time,
        step_length_s=step_length,
        status="running",
        started_at=datetime.now(UTC).isoformat(timespec="seconds"),
        engine_config=json.dumps(spec.engine.to_dict(), sort_keys=True),
        risknet_version=_version("risknet"),
    )


def replay(
    spec: ReplaySpec,
    sinks: Sequence[Callable[[str, str], Sink]] = (),
    on_step: Callable[[float, int, int], None] | None = None,
) -> RunRecord:
    """Score every (kept) frame of the recording into ``spec.out``; the final run row.

    ``sinks`` are factories ``(run_id, scenario) -> Sink``, made after the Parquet
    sink. Raises RecordingError before anything is written when the window holds no
    frame."""
    step_length = frame_stride(spec.recording, spec.step_length) / spec.recording.frame_rate
    stream = frames(spec.recording, spec.start_s, spec.end_s, spec.step_length)
    first = next(stream, None)
    if first is None:
        raise _no_frame(spec)
    record = _first_record(spec, step_length, first)
    # as a run: an id the dataset holds under any scenario is refused before anything
    # is written (its runs.parquet row would be replaced)
    found = stored_run(spec.out, spec.run_id)
    if found is not None:
        raise FileExistsError(f"run {spec.run_id} already has data under {found}")
    started = wallclock.perf_counter()
    parquet = ParquetSink(spec.out, spec.scenario, spec.run_id, step_length, spec.flush_steps)
    all_sinks: list[Sink] = [parquet]
    status, error = "failed", None
    tally = _Tally()
    try:
        all_sinks.extend(factory(spec.run_id, spec.scenario) for factory in sinks)
        upsert_run(spec.out, record)
        pace = _Pace(first.time) if spec.realtime else None
        for frame in _chain(first, stream):
            if pace is not None:
                pace.wait(frame.time)
            scores = score_frame(frame, spec.engine)
            state = ReplayStep(frame)
            for sink in all_sinks:
                sink.write(state, scores)
            tally.add(frame, scores)
            if on_step is not None:
                on_step(frame.time, frame.n, scores.pairs.size)
        status = "completed"
    except KeyboardInterrupt:
        status, error = "interrupted", "interrupted by the user"
        raise
    except BaseException as exc:
        error = failure_text(exc)
        raise
    finally:
        # as a run wraps up (bridge.sim.run): every sink closed, the row always written
        status, error, encounters, failure = close_run(all_sinks, parquet, status, error)
        if encounters is not None:
            record.encounters = encounters
        tally.finish(record, status, error, wallclock.perf_counter() - started)
        _count_agents(record, spec, first.time, tally.last_time)
        upsert_run(spec.out, record)
        if failure is not None:  # only for a run that had completed: nothing else is raised
            raise failure
    return record


def check_window(spec: ReplaySpec) -> None:
    """Raise RecordingError if the spec's window holds no frame (as :func:`replay`
    would, but before a command line opens Zenoh or draws its progress bar)."""
    if not has_frames(spec.recording, spec.start_s, spec.end_s, spec.step_length):
        raise _no_frame(spec)


def _no_frame(spec: ReplaySpec) -> RecordingError:
    source = spec.recording.source.get("tracks", "recording")
    start, end = spec.start_s, spec.end_s
    if start is None and end is None:
        return RecordingError(f"{source}: no frame (the tracks file has no rows)")
    if start is not None and end is not None:
        window = f"between {start:g} s and {end:g} s (--from, --to)"
    elif start is not None:
        window = f"from {start:g} s on (--from)"
    else:
        window = f"up to {end:g} s (--to)"
    return RecordingError(f"{source}: no frame {window}")


def _chain(first: Frame, rest):
    yield first
    yield from rest


class _Pace:
    """Waits until the wall clock has moved as far as the recording since its start."""

    def __init__(self, first_time: float) -> None:
        self.first_time = first_time
        self.wall0 = wallclock.perf_counter()

    def wait(self, time: float) -> None:
        delay = self.wall0 + (time - self.first_time) - wallclock.perf_counter()
        if delay > 0:
            wallclock.sleep(delay)


class _Tally:
    def __init__(self) -> None:
        self.steps = self.agent_steps = self.pairs = 0
        self.max_field = 0.0
        self.last_time = 0.0

    def add(self, frame: Frame, scores) -> None:
        self.steps += 1
        self.agent_steps += frame.n
        self.pairs += scores.pairs.size
        self.last_time = frame.time
        if scores.pairs.size:
            self.max_field = max(self.max_field, float(np.nanmax(scores.measures["field"])))

    def finish(self, record: RunRecord, status: str, error, wall_s: float) -> None:
        record.status, record.error = status, error
        record.finished_at = datetime.now(UTC).isoformat(timespec="seconds")
        record.wall_time_s = wall_s
        record.sim_time_s = self.last_time
        record.steps = self.steps
        record.agent_steps = self.agent_steps
        record.pairs_scored = self.pairs
        record.collisions = 0
        record.teleports = 0
        record.max_field = self.max_field


def _count_agents(record: RunRecord, spec: ReplaySpec, first_s: float, last_s: float) -> None:
    """Distinct agents of the replayed frames, by kind (from the recording's columns)."""
    rec = spec.recording
    times = rec.time_of(rec.frame)
    stride = frame_stride(rec, spec.step_length)
    rows = (times >= first_s - 1e-9) & (times <= last_s + 1e-9) & (rec.frame % stride == 0)
    tracks, first_row = np.unique(rec.track[rows], return_index=True)
    counts = np.bincount(rec.kind[rows][first_row].astype(np.int64), minlength=len(AgentKind))
    record.agents = int(tracks.size)
    record.agents_by_kind = json.dumps(
        {k.label: int(counts[k]) for k in AgentKind if counts[k]}, sort_keys=True
    )
