"""``risknet run`` and ``risknet demo``: headless runs with a progress bar and a summary."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from bridge.cli.common import (
    UserError,
    check_writable_dir,
    make_console,
    parse_params,
    positive_int,
)
from bridge.cli.control_args import control_hooks
from bridge.cli.live_args import add_publish_options, open_live
from bridge.sim.spec import DEFAULT_OUT, DEFAULT_STEP_LENGTH_S, FORECAST_MODELS
from bridge.store.layout import DEFAULT_FLUSH_STEPS

#: ``RISKNET_SWIG_STEP=1``: step SUMO through the SWIG wrapper (``RunSpec.release_gil``
#: False), which holds the GIL; for A/B measurements and as a fallback
SWIG_STEP_ENV = "RISKNET_SWIG_STEP"


def _spec_from_args(args: argparse.Namespace, scenario: str, out: Path):
    import sumo_scenarios
    from bridge.sim.run import new_run_id
    from bridge.sim.spec import RunSpec
    from risknet.config import ConfigError, EngineConfig, load_config, with_overrides

    try:
        given = getattr(args, "param", None) or []  # demo has no --param
        params = sumo_scenarios.resolve_params(scenario, parse_params(given))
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
        events = resolve_events(scenario, params, getattr(args, "event", None) or [], args.duration)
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
            flush_steps=args.flush_steps,
            release_gil=os.environ.get(SWIG_STEP_ENV) != "1",
            forecast=args.forecast_model if args.forecast else None,
            forecast_checkpoint=args.forecast_checkpoint,
            store_forecasts=args.store_forecasts,
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _forecast_hooks(args: argparse.Namespace, specs) -> dict:
    """The forecast hook factory of each spec's run id, with one learned predictor
    loaded for all of them (a checkpoint that does not load is refused here, before
    any output starts)."""
    from bridge.sim.forecast import Forecaster, ForecastHookFactory, load_predictor
    from bridge.sim.spec import ForecastError

    if not args.forecast:
        return {}
    try:
        predictor = (
            load_predictor(args.forecast_checkpoint) if args.forecast_model == "learned" else None
        )
    except ForecastError as exc:
        raise UserError(str(exc)) from None
    return {
        spec.run_id: ForecastHookFactory(
            Forecaster(spec.forecast, spec.scenario, predictor=predictor), spec.store_forecasts
        )
        for spec in specs
    }


def _run_with_progress(spec, console, show_progress: bool, sinks=(), hooks=()):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from bridge.control.commands import ControlError
    from bridge.sim.run import execute_run
    from bridge.sim.session import SumoError
    from bridge.sim.spec import ForecastError
    from bridge.store.runs import RunsFileError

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
            return execute_run(spec, on_step=on_step, sinks=sinks, hooks=hooks)
        except ControlError as exc:  # the run is wrapped up (row failed, data readable)
            raise UserError(f"{spec.run_id}: {exc}") from None
        except ForecastError as exc:  # e.g. a --forecast-checkpoint that does not load
            raise UserError(str(exc)) from None
        except SumoError as exc:
            raise UserError(str(exc)) from None
        except (FileExistsError, RunsFileError) as exc:  # changed since the check in _run_all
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
    title = "Top-risk pairs (highest RiskNet field per pair)"
    console.print(_top_table(summaries, "top_pairs", title, "field [N]"))
    if any(s.top_forecast_pairs for s in summaries):
        title = "Top forecast-risk pairs (highest risk_forecast per pair, eq. 29)"
        console.print(_top_table(summaries, "top_forecast_pairs", title, "risk_forecast"))
    root = summaries[0].out.resolve() if summaries else None
    console.print(f"Data: {root}  (runs.parquet, agents/, pairs/, collisions/)")
    console.print(
        'Read it: python -c "import pyarrow.dataset as ds; '
        f"print(ds.dataset('{root}/pairs', partitioning='hive').to_table().to_pandas()"
        ".nlargest(5, 'field'))\""
    )


def _top_table(summaries, which: str, title: str, value: str):
    from rich.markup import escape
    from rich.table import Table

    top = Table(title=title, title_justify="left")
    for col in ("scenario", "t [s]", "ego", "other", "kinds", value, "dist [m]", "|dv| [m/s]"):
        top.add_column(escape(col))  # '[s]' is not markup
    for s in summaries:
        for t in getattr(s, which)[:5]:
            top.add_row(
                s.scenario,
                f"{t.time:.1f}",
                t.ego_id,
                t.other_id,
                f"{t.ego_kind}/{t.other_kind}",
                f"{t.value:,.0f}" if t.value >= 100 else f"{t.value:.3g}",
                f"{t.distance:.1f}",
                f"{t.rel_speed:.1f}",
            )
    return top


def _live_sink_factories(bus, options, created) -> tuple:
    from bridge.live.sink import zenoh_sink_factory
    from bridge.sim.network import network_sink_factory

    if bus is None:
        return ()
    # the network queryable first: it answers before the run's liveliness token appears
    return (network_sink_factory(bus), zenoh_sink_factory(bus, options, created))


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
            f"after the last step (the last row groups, PET's last slabs, the encounters "
            f"table): {finish:.2f} s\n"
            + f"{s.background_steps} of {s.steps} steps finished on the 2nd thread"
            + (", overlapping SUMO's steps" if s.background_phases else "")
        )
        console.print(table)


def _run_all(args: argparse.Namespace, specs, header: str) -> int:
    """Run the specs one after the other with one Zenoh session, then print the summary."""
    from bridge.store.runs import RunsFileError, stored_run

    check_writable_dir(Path(args.out))
    # a --run-id the dataset holds, before Zenoh opens and the header prints (the run
    # itself refuses it too, for callers of execute_run)
    for spec in specs:
        try:
            found = stored_run(spec.out, spec.run_id)
        except RunsFileError as exc:
            raise UserError(str(exc)) from None
        if found is not None:
            raise UserError(
                f"run {spec.run_id} already has data under {found}; "
                "choose another --run-id or another --out"
            )
    forecast_hooks = _forecast_hooks(args, specs)
    bus, live_options = open_live(args)
    live_sinks: list = []  # the ZenohSinks the factory makes, for their figures
    try:
        console = make_console()
        stdout = make_console(sys.stdout)
        stdout.print(header)
        _print_live_start(stdout, bus, [spec.run_id for spec in specs])
        factories = _live_sink_factories(bus, live_options, live_sinks)
        hooks = control_hooks(args, bus, live_sinks)
        summaries = [
            _run_with_progress(
                spec,
                console,
                not args.no_progress,
                sinks=factories,
                # the forecast after control: the controller hears risk_forecast
                hooks=[
                    *hooks,
                    *([forecast_hooks[spec.run_id]] if spec.run_id in forecast_hooks else []),
                ],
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


def add_run_options(p: argparse.ArgumentParser, duration: float, params: bool = True) -> None:
    """The options ``run`` and ``demo`` share; ``params``: with ``--param`` (the demo
    runs every family at its defaults, so it has none)."""
    p.add_argument("--seed", type=int, default=1, help="seed of demand and SUMO (default 1)")
    p.add_argument(
        "--duration",
        type=float,
        default=duration,
        help=f"simulated seconds, at most one simulated day (default {duration:g})",
    )
    p.add_argument(
        "--step-length",
        type=float,
        default=DEFAULT_STEP_LENGTH_S,
        help=f"SUMO step length in seconds (default {DEFAULT_STEP_LENGTH_S:g})",
    )
    p.add_argument("--out", default=DEFAULT_OUT, help="dataset root folder")
    if params:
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
        default=DEFAULT_FLUSH_STEPS,
        help=f"steps buffered per Parquet row group (default {DEFAULT_FLUSH_STEPS}); a part file "
        "holds 4 row groups, so a killed run loses at most 4x this many steps",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--profile",
        action="store_true",
        help="after the summary, where the wall time went: ms per step by phase",
    )
    g = p.add_argument_group("risk forecasting (paper eq. 26-30)")
    g.add_argument(
        "--forecast",
        action="store_true",
        help="forecast every agent every 0.2 s and score pairs.risk_forecast / "
        "agents.risk_forecast (parameters: --set forecast.KEY=VALUE)",
    )
    g.add_argument(
        "--forecast-model",
        choices=FORECAST_MODELS,
        default="learned",
        help="learned: the trajectory predictor (default); cv / ca: constant "
        "velocity / acceleration with fitted covariances",
    )
    g.add_argument(
        "--forecast-checkpoint",
        metavar="FILE.pt",
        help="a predictor checkpoint for --forecast-model learned (default: the shipped one)",
    )
    g.add_argument(
        "--store-forecasts",
        action="store_true",
        help="also write the forecasts table: every agent's modes at every forecast time",
    )
    add_publish_options(p)
