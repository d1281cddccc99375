"""``risknet replay`` and ``risknet export``: recordings in, runs out (docs/recordings.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bridge.cli.common import UserError, check_writable_dir, make_console, positive_int
from bridge.cli.live_args import add_publish_options, open_live
from bridge.recordings.formats import EXPORT_FORMATS, REPLAY_FORMATS


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", help="a recording: a folder with data/NN_tracks.csv ..., or the files")
    p.add_argument("--format", required=True, choices=REPLAY_FORMATS, help="the dataset's layout")
    p.add_argument("--recording", type=int, help="recording number NN (needed if PATH has several)")
    p.add_argument("--from", dest="start", type=float, metavar="S", help="first second to replay")
    p.add_argument("--to", dest="end", type=float, metavar="S", help="last second to replay")
    p.add_argument(
        "--step-length", type=float, metavar="DT", help="replay every DT s (default: every frame)"
    )
    p.add_argument(
        "--out", default="risknet-replay", help="dataset root folder (default risknet-replay)"
    )
    p.add_argument("--run-id", help="run id (default: replay-FORMAT-rNN-time-stamp)")
    p.add_argument("--config", metavar="FILE.toml", help="engine parameters (TOML)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="engine parameter")
    p.add_argument(
        "--realtime", action="store_true", help="pace the replay to the wall clock (live use)"
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="highD: compare the engine's thw/ttc with the recording's own (JSON on stdout)",
    )
    p.add_argument("--flush-steps", type=positive_int, default=200, help="steps per row group")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_publish_options(p)


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", help="dataset root (as written by 'risknet run' or 'risknet replay')")
    p.add_argument("--run", required=True, metavar="R", help="the run id to export")
    p.add_argument("--format", required=True, choices=EXPORT_FORMATS, help="what to write")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write into")
    p.add_argument("--recording", type=int, default=1, help="recording number NN (default 1)")


def _read(args: argparse.Namespace):
    from bridge.recordings.errors import RecordingError
    from bridge.recordings.replay import read_recording

    try:
        return read_recording(args.path, args.format, args.recording)
    except RecordingError as exc:
        raise UserError(str(exc)) from None


def _engine(args: argparse.Namespace):
    from risknet.config import ConfigError, EngineConfig, load_config, with_overrides

    try:
        engine = load_config(args.config) if args.config else EngineConfig()
        return with_overrides(engine, args.set or [])
    except ConfigError as exc:
        raise UserError(str(exc)) from None


def cmd_replay(args: argparse.Namespace) -> int:
    from bridge.recordings.errors import RecordingError
    from bridge.recordings.recording import frame_stride
    from bridge.recordings.replay import ReplaySpec, check_window, new_replay_id
    from bridge.store.runs import RunsFileError

    if args.compare and args.format != "highd":
        raise UserError("--compare needs --format highd (only highD has its own thw/ttc)")
    if args.start is not None and args.end is not None and args.end < args.start:
        raise UserError(f"--to {args.end:g} is before --from {args.start:g}")
    engine = _engine(args)
    recording, own = _read(args)
    try:
        frame_stride(recording, args.step_length)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    out = Path(args.out)
    check_writable_dir(out)
    try:
        spec = ReplaySpec(
            recording=recording,
            out=out,
            run_id=args.run_id or new_replay_id(recording),
            engine=engine,
            start_s=args.start,
            end_s=args.end,
            step_length=args.step_length,
            realtime=args.realtime,
            flush_steps=args.flush_steps,
        )
    except ValueError as exc:  # a --run-id that cannot name a run
        raise UserError(str(exc)) from None
    try:
        check_window(spec)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    bus, options = open_live(args)
    try:
        record = _replay_with_progress(spec, bus, options, args.no_progress)
    except (RecordingError, FileExistsError, RunsFileError) as exc:  # a stored --run-id,
        raise UserError(str(exc)) from None  # a runs.parquet that cannot be read
    finally:
        if bus is not None:
            bus.close()
    stdout = make_console(sys.stdout)
    stdout.print(
        f"replayed {spec.scenario} recording {recording.recording_id:02d} as {record.run_id}: "
        f"{record.steps:,} steps, {record.agents:,} agents ({record.agents_by_kind}), "
        f"{record.pairs_scored:,} pairs scored, {record.encounters or 0:,} encounters, "
        f"{record.wall_time_s:.1f} s -> {out}"
    )
    if args.compare:
        from bridge.recordings.compare import compare_highd

        result = compare_highd(recording, own, out, spec.scenario, record.run_id)
        print(json.dumps(result, indent=2))
    return 0


def _zenoh_sinks(bus, options) -> tuple:
    """The replay's sink factories ``(run_id, scenario) -> Sink``: the Zenoh sink of
    'risknet run' with its options, or none without a bus."""
    if bus is None:
        return ()
    from bridge.live.sink import ZenohSink

    def zenoh_sink(run_id: str, scenario: str):
        return ZenohSink(
            bus.session,
            run_id,
            scenario=scenario,
            alerts=options.alerts,
            queue_steps=options.queue_steps,
            status_period_s=options.status_period_s,
            budget=options.budget,
            stats_dir=options.stats_dir,
        )

    return (zenoh_sink,)


def _replay_with_progress(spec, bus, options, quiet: bool):
    from rich.progress import BarColumn, Progress, TextColumn

    from bridge.recordings.replay import replay

    factories = _zenoh_sinks(bus, options)
    if bus is not None:
        print(f"zenoh: publishing risknet/{spec.run_id}/** ({bus.where()})", file=sys.stderr)
    rec = spec.recording
    total = float(rec.time_of(int(rec.frame.max()))) if rec.rows else 0.0
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:>7.1f}/{task.total:.0f} s"),
        TextColumn("{task.fields[agents]:>4} agents {task.fields[pairs]:>6} pairs"),
    )
    with Progress(*columns, console=make_console(), disable=quiet) as bar:
        task = bar.add_task(spec.scenario, total=total, agents=0, pairs=0)

        def on_step(time: float, agents: int, pairs: int) -> None:
            bar.update(task, completed=time, agents=agents, pairs=pairs)

        return replay(spec, sinks=factories, on_step=on_step)


def cmd_export(args: argparse.Namespace) -> int:
    from bridge.recordings.errors import RecordingError
    from bridge.recordings.export import export_run

    out = Path(args.out)
    if not Path(args.data).is_dir():
        raise UserError(f"{args.data}: no such folder (expected a risknet dataset root)")
    check_writable_dir(out)
    try:
        files = export_run(args.data, args.run, args.format, out, args.recording)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    print(f"exported run {args.run} as {args.format}: " + ", ".join(str(f) for f in files))
    return 0
