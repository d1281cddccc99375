"""The ``risknet`` command.

Errors in user input print one line on stderr and exit with code 2, before
anything is written.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

EXIT_USAGE = 2


class UserError(Exception):
    """Bad input from the user: reported as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not usage + error
        raise UserError(f"{message} (see '{self.prog} --help')")


def _terminal():
    """A stream on the real stderr that stays there while SUMO's output is redirected."""
    return os.fdopen(os.dup(2), "w", buffering=1)


def _console(stream=None):
    """Progress goes to stderr (kept there while SUMO's output is redirected), results to stdout."""
    from rich.console import Console

    stream = stream or _terminal()
    # Off a terminal (CI logs, pipes) rich would squeeze tables into 80 columns.
    return Console(file=stream, highlight=False, width=None if stream.isatty() else 140)


def _parse_params(items: Sequence[str]) -> dict[str, str]:
    params: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--param expects KEY=VALUE, got {item!r}")
        params[key.strip()] = value.strip()
    return params


def check_writable_dir(path: Path) -> None:
    """Refuse an output folder that cannot be created or written; leaves nothing behind."""
    existing = path
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"--out {path}: {existing} exists and is not a folder")
    try:
        # A real write, not os.access: root passes access checks on read-only
        # mounts and pseudo file systems.
        tempfile.TemporaryDirectory(dir=existing, prefix=".risknet-probe-").cleanup()
    except OSError as exc:
        raise UserError(f"--out {path}: cannot write in {existing} ({exc.strerror})") from None


# -- scenarios ---------------------------------------------------------------
def cmd_scenarios(args: argparse.Namespace) -> int:
    import sumo_scenarios
    from bridge.events import catalogue

    if args.json:
        out = {
            name: {
                "description": fam.description,
                "params": {p.name: p.to_dict() for p in fam.params},
                "events": {
                    kind: entry for kind, entry in catalogue().items() if name in entry["families"]
                },
            }
            for name, fam in sumo_scenarios.FAMILIES.items()
        }
        print(json.dumps(out, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    console = Console(highlight=False, width=None if sys.stdout.isatty() else 140)
    for name, fam in sumo_scenarios.FAMILIES.items():
        table = Table(title=f"[bold]{name}[/bold]: {fam.description}", title_justify="left")
        for col in ("parameter", "type", "default", "allowed", "meaning"):
            table.add_column(col)
        for p in fam.params:
            if p.choices:
                allowed = ", ".join(map(str, p.choices))
            elif p.minimum is not None or p.maximum is not None:
                low = "" if p.minimum is None else p.minimum
                high = "" if p.maximum is None else p.maximum
                allowed = f"{low}..{high}"
            else:
                allowed = ""
            table.add_row(p.name, p.kind.__name__, str(p.default), allowed, p.help)
        console.print(table)
    console.print("Set a parameter with: risknet run FAMILY --param NAME=VALUE")
    _print_event_kinds(console)
    return 0


def _print_event_kinds(console) -> None:
    from rich.table import Table

    from bridge.events import KINDS

    table = Table(
        title="[bold]event kinds[/bold] (risknet run FAMILY --event KIND[:P=V,...])",
        title_justify="left",
    )
    for col in ("event", "fits", "parameter", "type", "default", "allowed", "meaning"):
        table.add_column(col)
    for kind in KINDS.values():
        fits = ", ".join(kind.families)
        if kind.name == "red_light_run":
            fits += " (control=signal)"
        for k, p in enumerate(kind.params):
            if p.choices:
                allowed = ", ".join(map(str, p.choices))
            elif p.kind is bool:
                allowed = "true, false"
            else:
                allowed = f"{p.minimum:g}..{p.maximum:g}"
            first = k == 0
            table.add_row(
                kind.name if first else "",
                fits if first else "",
                p.name,
                p.kind.__name__,
                str(p.default),
                allowed,
                p.help,
            )
        table.add_section()
    console.print(table)


# -- measures ----------------------------------------------------------------
def _direction(column) -> str:
    if column.higher_is_riskier is None:
        return "part/context"
    return "higher = riskier" if column.higher_is_riskier else "lower = riskier"


def cmd_measures(args: argparse.Namespace) -> int:
    from risknet.config import EngineConfig
    from risknet.measures import MEASURES

    engine = EngineConfig().to_dict()
    if args.json:
        out = {
            "columns": {
                c.name: {
                    "measure": m.name,
                    "unit": c.unit,
                    "higher_is_riskier": c.higher_is_riskier,
                    "description": c.description,
                }
                for m in MEASURES.values()
                for c in m.columns
            },
            "parameters": engine,
        }
        print(json.dumps(out, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    console = Console(highlight=False, width=None if sys.stdout.isatty() else 140)
    table = Table(title="Measures (columns of the pairs table)", title_justify="left")
    for col in ("column", "measure", "unit", "direction", "meaning"):
        table.add_column(col)
    for m in MEASURES.values():
        for c in m.columns:
            table.add_row(c.name, m.name, c.unit, _direction(c), c.description)
    console.print(table)
    params = Table(
        title="Engine parameters (--config FILE.toml or --set SECTION.KEY=VALUE)",
        title_justify="left",
    )
    for col in ("section", "key", "default"):
        params.add_column(col)
    for section, values in engine.items():
        for key, value in values.items():
            params.add_row(section, key, json.dumps(value))
    console.print(params)
    return 0


# -- bench -------------------------------------------------------------------
def cmd_bench(args: argparse.Namespace) -> int:
    from bridge import bench

    only = tuple(args.only or ())
    console = _console()
    report = bench.run_bench(
        quick=args.quick,
        only=only,
        on_section=None if args.json else lambda name: console.print(f"bench: {name} ..."),
    )
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0 if not report["errors"] else 1
    from rich.table import Table

    out = _console(sys.stdout)
    m = report["machine"]
    out.print(
        f"risknet bench ({'quick' if args.quick else 'full'}), {report['date']}, "
        f"{m['cpu']}, {m['cores']} cores, Python {m['python']}"
    )
    figures = Table(title="Figures", title_justify="left")
    figures.add_column("key")
    figures.add_column("value", justify="right")
    for key, value in bench._flatten_for_table(report):
        figures.add_row(key, value)
    out.print(figures)
    targets = Table(title="Targets", title_justify="left")
    for col in ("key", "measured", "target", ""):
        targets.add_column(col)
    for key, got, target, verdict in bench.target_rows(report):
        targets.add_row(key, f"{got:,.3f}" if isinstance(got, float) else str(got), target, verdict)
    out.print(targets)
    for name, error in report["errors"].items():
        if not name.endswith("_traceback"):
            out.print(f"[red]section {name} failed: {error}[/red]")
    return 0 if not report["errors"] else 1


# -- run ---------------------------------------------------------------------
def _spec_from_args(args: argparse.Namespace, scenario: str, out: Path):
    import sumo_scenarios
    from bridge.run import RunSpec, new_run_id
    from risknet.config import ConfigError, EngineConfig, load_config, with_overrides

    try:
        params = sumo_scenarios.resolve_params(scenario, _parse_params(args.param or []))
    except sumo_scenarios.ScenarioError as exc:
        raise UserError(str(exc)) from None
    try:
        engine = load_config(args.config) if args.config else EngineConfig()
        engine = with_overrides(engine, args.set or [])
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    try:
        sumo_args = tuple(shlex.split(args.sumo_args or ""))
    except ValueError as exc:
        raise UserError(f"--sumo-args: {exc}") from None
    from bridge.events import EventError, resolve_events

    try:
        events = resolve_events(scenario, params, getattr(args, "event", None) or [])
    except EventError as exc:
        raise UserError(str(exc)) from None
    try:
        return RunSpec(
            scenario=scenario,
            params=params,
            seed=args.seed,
            duration=args.duration,
            step_length=args.step_length,
            out=out,
            sumo_args=sumo_args,
            engine=engine,
            run_id=getattr(args, "run_id", None) or new_run_id(scenario, args.seed),
            events=events,
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _run_with_progress(spec, console, show_progress: bool, flush_steps: int, sinks=()):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from bridge.run import execute_run
    from bridge.stepper import SumoError

    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:>6.1f}/{task.total:.0f} s sim"),
        TextColumn("{task.fields[agents]:>4} agents {task.fields[pairs]:>6} pairs"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console, disable=not show_progress, transient=False) as bar:
        task = bar.add_task(spec.scenario, total=spec.duration, agents=0, pairs=0)

        def on_step(sim_time: float, agents: int, pairs: int) -> None:
            bar.update(task, completed=sim_time, agents=agents, pairs=pairs)

        try:
            return execute_run(
                spec, on_step=on_step, writer_options={"flush_steps": flush_steps}, sinks=sinks
            )
        except SumoError as exc:
            raise UserError(str(exc)) from None


def _print_summary(console, summaries) -> None:
    from rich.table import Table

    runs = Table(title="Runs", title_justify="left")
    for col in (
        "run",
        "status",
        "sim s",
        "wall s",
        "agents",
        "by kind",
        "agent-steps",
        "pairs scored",
        "collisions",
    ):
        runs.add_column(col)
    for s in summaries:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(s.agents_by_kind.items()))
        runs.add_row(
            s.run_id,
            s.status,
            f"{s.sim_time_s:.1f}",
            f"{s.wall_time_s:.1f}",
            str(s.agents),
            kinds,
            f"{s.agent_steps:,}",
            f"{s.pairs_scored:,}",
            str(s.collisions),
        )
    console.print(runs)
    top = Table(title="Top-risk pairs (highest RiskNet field per pair)", title_justify="left")
    for col in (
        "scenario",
        "t [s]",
        "ego",
        "other",
        "kinds",
        "field [N]",
        "dist [m]",
        "|dv| [m/s]",
    ):
        top.add_column(col)
    for s in summaries:
        for t in s.top_pairs[:5]:
            top.add_row(
                s.scenario,
                f"{t.time:.1f}",
                t.ego_id,
                t.other_id,
                f"{t.ego_kind}/{t.other_kind}",
                f"{t.field:,.0f}",
                f"{t.distance:.1f}",
                f"{t.rel_speed:.1f}",
            )
    console.print(top)
    root = summaries[0].out.resolve() if summaries else None
    console.print(f"Data: {root}  (runs.parquet, agents/, pairs/, collisions/)")
    console.print(
        'Read it: python -c "import pyarrow.dataset as ds; '
        f"print(ds.dataset('{root}/pairs', partitioning='hive').to_table().to_pandas()"
        ".nlargest(5, 'field'))\""
    )


def _open_live(args: argparse.Namespace):
    """Check the Zenoh options and open the session before anything is written.

    Returns ``(bus, options, sinks)``: bus is None with --no-zenoh; ``sinks``
    collects the ZenohSinks made by the factory, for their figures.
    """
    from bridge import live

    try:
        options = live.live_options_from_args(args)
        bus = live.open_bus(options)
    except (live.ZenohConfigError, live.ZenohUnavailable) as exc:
        raise UserError(str(exc)) from None
    if bus is not None:
        for warning in bus.warnings:
            print(f"risknet: warning: {warning}", file=sys.stderr)
    return bus, options, []


def _live_sink_factories(bus, options, created) -> tuple:
    from bridge import live

    return () if bus is None else (live.zenoh_sink_factory(bus, options, created),)


def _print_live_start(console, bus, run_ids) -> None:
    if bus is None:
        return
    for note in bus.notes:
        console.print(note)
    keys = ", ".join(f"risknet/{run_id}/**" for run_id in run_ids)
    console.print(f"zenoh: publishing {keys} ({bus.where()}); watch it: {bus.subscribe_hint()}")


def _print_live_end(console, sinks) -> None:
    for sink in sinks:
        s = sink.stats()
        sent = ", ".join(f"{k} {v:,}" for k, v in sorted(s["published"].items())) or "nothing"
        console.print(
            f"zenoh: {sink.run_id}: sent {sent}; {s['dropped_steps']} steps dropped at hand-off; "
            f"{s['write_cpu_us_per_step']:.0f} us/step in the run's write"
        )


def _print_profile(console, summaries) -> None:
    from rich.table import Table

    for s in summaries:
        table = Table(title=f"Where the time went: {s.run_id}", title_justify="left")
        for col in ("phase", "ms per step", "share of wall"):
            table.add_column(col, justify="right" if col != "phase" else "left")
        steps = max(s.steps, 1)
        rows = dict(s.phase_time_s)
        finish = rows.pop("finish", 0.0)
        stepping = sum(v for k, v in rows.items() if k not in s.background_phases)
        rows["other (start, loop, progress)"] = s.wall_time_s - stepping - finish
        for name, seconds in rows.items():
            share = seconds / s.wall_time_s if s.wall_time_s else 0.0
            label = f"{name} (2nd thread)" if name in s.background_phases else name
            table.add_row(label, f"{1000 * seconds / steps:.2f}", f"{share:.1%}")
        table.caption = (
            f"after the last step (closing the files, encounters and PET): {finish:.2f} s; "
            "engine includes loading the compiled kernels, once per process (~0.4 s)"
            + f"; {s.background_steps} of {s.steps} steps finished on the 2nd thread"
            + (", overlapping SUMO's steps" if s.background_phases else "")
        )
        console.print(table)


def _run_all(args: argparse.Namespace, specs, header: str) -> int:
    """Run the specs one after the other with one Zenoh session, then print the summary."""
    check_writable_dir(Path(args.out))
    bus, live_options, live_sinks = _open_live(args)
    try:
        console = _console()
        stdout = _console(sys.stdout)
        stdout.print(header)
        _print_live_start(stdout, bus, [spec.run_id for spec in specs])
        factories = _live_sink_factories(bus, live_options, live_sinks)
        summaries = [
            _run_with_progress(
                spec, console, not args.no_progress, args.flush_steps, sinks=factories
            )
            for spec in specs
        ]
        _print_summary(stdout, summaries)
        _print_live_end(stdout, live_sinks)
        if getattr(args, "profile", False):
            _print_profile(stdout, summaries)
    finally:
        if bus is not None:
            bus.close()
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    spec = _spec_from_args(args, args.scenario, out)
    header = (
        f"run {args.scenario} {spec.run_id}: seed {spec.seed}, {spec.duration:g} s at "
        f"{spec.step_length:g} s steps -> {out}"
    )
    return _run_all(args, [spec], header)


def cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    specs = [
        _spec_from_args(args, family, out) for family in ("highway", "intersection", "roundabout")
    ]
    header = (
        f"risknet demo: 3 scenario families, {args.duration:g} simulated s each, "
        f"scored every {args.step_length:g} s step -> {out}"
    )
    return _run_all(args, specs, header)


def cmd_subscribe(args: argparse.Namespace) -> int:
    from bridge import live, subscribe

    try:
        return subscribe.main(args)
    except live.ZenohConfigError as exc:
        raise UserError(str(exc)) from None


def positive_int(text: str) -> int:
    """argparse type: an integer > 0 (also used by the campaign command)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _add_run_options(p: argparse.ArgumentParser, duration: float) -> None:
    p.add_argument("--seed", type=int, default=1, help="seed of demand and SUMO (default 1)")
    p.add_argument(
        "--duration",
        type=float,
        default=duration,
        help=f"simulated seconds, at most 86400 (default {duration:g})",
    )
    p.add_argument(
        "--step-length", type=float, default=0.1, help="SUMO step length in seconds (default 0.1)"
    )
    p.add_argument("--out", default="risknet-data", help="dataset root folder")
    p.add_argument(
        "--param",
        action="append",
        metavar="KEY=VALUE",
        help="scenario parameter (see 'risknet scenarios'); repeatable",
    )
    p.add_argument("--config", metavar="FILE.toml", help="engine parameters (TOML)")
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="override one engine parameter, e.g. rss.response_time_s=0.5 "
        "(see 'risknet measures'); repeatable",
    )
    p.add_argument(
        "--sumo-args",
        metavar="'ARGS'",
        default="",
        help="extra SUMO options, passed unchanged (e.g. '--fcd-output fcd.xml')",
    )
    p.add_argument(
        "--flush-steps",
        type=positive_int,
        default=200,
        help="steps buffered per Parquet row group (default 200); a part file "
        "holds 4 row groups, so a killed run loses at most 4x this many steps",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--profile",
        action="store_true",
        help="after the summary, where the wall time went: ms per step by phase",
    )
    from bridge.live_options import add_publish_options

    add_publish_options(p)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="risknet", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("scenarios", help="list scenario families and their parameters")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("bench", help="performance figures, as ratios measured in one run")
    p.add_argument("--quick", action="store_true", help="short version, under a minute")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument(
        "--only",
        action="append",
        choices=("engine", "scaling", "sumo", "zenoh", "campaign", "predict"),
        help="run only this section (repeatable)",
    )
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("measures", help="list the risk measures and the engine parameters")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_measures)

    p = sub.add_parser("run", help="one headless simulation, scored every step, into Parquet")
    p.add_argument("scenario", help="scenario family: highway, intersection or roundabout")
    _add_run_options(p, duration=60.0)
    p.add_argument("--run-id", help="run id (default: scenario, seed, time stamp)")
    p.add_argument(
        "--event",
        action="append",
        metavar="KIND[:P=V,...]",
        help="inject a long-tail event, e.g. cut_in:gap=4 (see 'risknet scenarios'); repeatable",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="a short run of every scenario family into one dataset")
    _add_run_options(p, duration=120.0)
    p.set_defaults(func=cmd_demo, out="risknet-demo")

    from bridge.live_options import add_subscribe_arguments

    p = sub.add_parser("subscribe", help="live view of the runs publishing over Zenoh")
    add_subscribe_arguments(p)
    p.set_defaults(func=cmd_subscribe)

    from bridge.campaign import add_campaign_arguments, cmd_campaign

    p = sub.add_parser("campaign", help="many headless runs from a TOML matrix, resumable")
    add_campaign_arguments(p)
    p.set_defaults(func=cmd_campaign)

    from risknet.predict.cli import add_evaluate_arguments, add_train_arguments

    add_train_arguments(sub.add_parser("train", help="train the trajectory predictor"))
    add_evaluate_arguments(sub.add_parser("evaluate", help="evaluate a predictor checkpoint"))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from bridge.allocator import retain_freed_heap

    retain_freed_heap()  # large scenes: no page faults on every step's columns
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command == "demo" and args.param:
            raise UserError("demo takes no --param; use 'risknet run FAMILY --param ...'")
        return args.func(args)
    except UserError as exc:
        print(f"risknet: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("risknet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
