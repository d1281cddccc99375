"""The whole service against SUMO itself: bare stepping, SUMO's SSM device, and risknet.

Three modes of the same scenario, demand, seed and length, each in a fresh
process (libsumo holds one simulation per process), alternating; a figure that
compares two modes is the median of each repeat's own (the repeat's runs were
back to back):

- ``bare``: the libsumo session alone: the same subscriptions and Frame
  building as a risknet run, nothing else (the ceiling of any co-simulation);
- ``ssm``: ``bare`` plus SUMO's SSM device on every vehicle computing TTC,
  DRAC and PET (what a user would otherwise switch on);
- ``full``: ``risknet run`` as the command line runs it: neighbours, the field
  and every baseline, Parquet, and Zenoh publishing (unless ``zenoh=False``).

Each is timed from the scenario build (cached network) to SUMO's close, and
reports vehicle-steps/s and the process's peak resident memory.
"""

from __future__ import annotations

import multiprocessing as mp
import resource
import statistics
import tempfile
import time
from pathlib import Path

# ~380 vehicles on a 5 km highD-like motorway (3 lanes per direction).
HIGHWAY_400 = {"length": 5000, "demand": 5500}

SSM_ARGS = ("--device.ssm.probability", "1", "--device.ssm.measures", "TTC DRAC PET")


def param_args(params: dict) -> list[str]:
    """Scenario parameters as ``risknet run`` arguments: ``--param KEY=VALUE`` each."""
    return [arg for key, value in params.items() for arg in ("--param", f"{key}={value}")]


def _peak_rss_mb() -> float:
    """This process's peak resident memory. Not ru_maxrss: Linux carries that over
    exec, so a spawned child would report its parent's peak."""
    try:
        with open("/proc/self/status", encoding="utf-8") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def compile_bytecode() -> bool:
    """Write the bytecode of risknet's own packages, as ``pip install`` does and as a
    first import does unless ``PYTHONDONTWRITEBYTECODE`` is set. Without it, every
    process of an editable install compiles the modules it imports from source: ~0.18 s
    of a one-step run, and ~20 ms inside a full run's clock (the kernels' module and
    the forecaster's, imported when the run starts), which no warm installation pays.
    True if all were written or up to date (a read-only installation keeps what pip
    compiled)."""
    import compileall

    import bridge
    import risknet
    import sumo_scenarios

    folders = [Path(package.__file__).parent for package in (bridge, risknet, sumo_scenarios)]
    return all([compileall.compile_dir(folder, quiet=2) for folder in folders])


def _stepping(family, params, seed, duration, step_length, extra_args, tmp) -> dict:
    import sumo_scenarios
    from bridge.sim.session import SumoSession, build_sumo_command

    t0 = time.perf_counter()
    built = sumo_scenarios.build(family, params, seed, duration, tmp)
    command = build_sumo_command(
        net_file=str(built.net_file),
        route_files=tuple(map(str, built.route_files)),
        additional_files=tuple(map(str, built.additional_files)),
        scenario_options=tuple(built.sumo_options),
        step_length=step_length,
        seed=seed,
        duration=duration,
        extra_args=tuple(extra_args),
    )
    session = SumoSession(command, log_path=Path(tmp) / "sumo.log")
    session.start()
    agent_steps = steps = 0
    while session.last_time + 0.5 * step_length < duration:
        agent_steps += session.step().frame.n
        steps += 1
    session.close()
    return {"wall_s": time.perf_counter() - t0, "agent_steps": agent_steps, "steps": steps}


def _full(family, params, seed, duration, step_length, zenoh, tmp, release_gil=True, forecast=None):
    # Imports are not run cost: ``bare`` imports libsumo and the stepper before its
    # clock starts, so ``full`` imports what a run needs (numba, pandas, pyarrow,
    # Zenoh; ~0.8 s) before its own. Compiling/loading the kernels stays inside.
    from bridge.live.bus import open_bus
    from bridge.live.options import LiveOptions
    from bridge.live.sink import zenoh_sink_factory
    from bridge.sim.allocator import retain_freed_heap
    from bridge.sim.run import execute_run
    from bridge.sim.spec import RunSpec
    from bridge.store.runs import read_runs

    retain_freed_heap()  # as the risknet command does
    out = Path(tmp) / "data"
    t0 = time.perf_counter()
    spec = RunSpec(family, params=dict(params), seed=seed, duration=duration,
                   step_length=step_length, out=out, release_gil=release_gil,
                   forecast=forecast)  # fmt: skip
    bus = None
    try:
        if zenoh:
            options = LiveOptions()
            bus = open_bus(options)
            summary = execute_run(spec, sinks=[zenoh_sink_factory(bus, options)])
        else:
            summary = execute_run(spec)
    finally:
        if bus is not None:
            bus.close()
    wall = time.perf_counter() - t0
    if summary.status != "completed":
        raise RuntimeError(f"risknet run ended {summary.status}")
    row = read_runs(out).to_pylist()[0]  # as the run reads it: no pyarrow.dataset
    return {"wall_s": wall, "agent_steps": row["agent_steps"], "steps": row["steps"],
            "pairs": row["pairs_scored"]}  # fmt: skip


def _child(mode, family, params, seed, duration, step_length, zenoh, release_gil, queue):
    import contextlib
    import io

    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        if mode == "full" or mode.startswith("forecast_"):
            forecast = mode.removeprefix("forecast_") if mode != "full" else None
            result = _full(family, params, seed, duration, step_length, zenoh, tmp, release_gil,
                           forecast)  # fmt: skip
        else:
            extra = (*SSM_ARGS, "--device.ssm.file", str(Path(tmp) / "ssm.xml"))
            result = _stepping(family, params, seed, duration, step_length,
                               extra if mode == "ssm" else (), tmp)  # fmt: skip
    result["peak_rss_mb"] = _peak_rss_mb()
    queue.put(result)


def measure(
    mode: str,
    family: str = "highway",
    params=None,
    seed: int = 1,
    duration: float = 60.0,
    step_length: float = 0.1,
    zenoh: bool = True,
    release_gil: bool = True,
) -> dict:
    """One run of ``mode`` (bare, ssm, full, forecast_learned, forecast_cv, forecast_ca) in
    a fresh spawned process (``release_gil``: RunSpec's)."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(mode, family, dict(params or {}), seed, duration,
                                            step_length, zenoh, release_gil, queue))  # fmt: skip
    proc.start()
    try:
        result = queue.get(timeout=900)
    finally:
        proc.join(timeout=60)
    result["vehicle_steps_per_s"] = result["agent_steps"] / result["wall_s"]
    return result


def pair_order(modes: tuple[str, ...], repeat: int) -> tuple[str, ...]:
    """The order of a repeat's runs: as given, then reversed, and so on. A repeat's later
    runs tend to be faster (bare stepping twice in a row: the second run 3-12 % faster,
    medians of 6-8 pairs, docs/performance.md), so a fixed order would favour the mode
    run last."""
    return tuple(modes) if repeat % 2 == 0 else tuple(reversed(modes))


def compare(
    family: str = "highway",
    params=None,
    seed: int = 1,
    duration: float = 60.0,
    step_length: float = 0.1,
    repeats: int = 2,
    modes=("bare", "ssm", "full"),
) -> dict:
    """Alternate the modes ``repeats`` times: medians of vehicle-steps/s, and the ratios
    and added costs paired (each repeat's own, then the median)."""
    params = HIGHWAY_400 if params is None and family == "highway" else (params or {})
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    for repeat in range(repeats):
        for mode in pair_order(modes, repeat):
            runs[mode].append(measure(mode, family, params, seed, duration, step_length))
    rate = {m: statistics.median(r["vehicle_steps_per_s"] for r in runs[m]) for m in modes}
    memory = {m: max(r["peak_rss_mb"] for r in runs[m]) for m in modes}
    last = runs[modes[0]][-1]
    out = {
        "e2e_scenario": family,
        "e2e_params": params,
        "e2e_sim_s": duration,
        "e2e_vehicles_per_step": round(last["agent_steps"] / last["steps"], 1),
        **{f"{m}_vehicle_steps_per_s": round(rate[m]) for m in modes},
        **{f"{m}_peak_rss_mb": round(memory[m], 1) for m in modes},
    }
    if "full" in modes and "bare" in modes:
        # Paired: each repeat's modes ran back to back, so a repeat's own ratio sees one
        # state of the shared machine; the median of those sets aside a repeat that a
        # slow spell hit. A ratio of the modes' medians mixes runs minutes apart: with
        # the 5,000-vehicle city's repeats at 0.571, 0.85 and 0.84 it read 0.729.
        per_repeat = [f["vehicle_steps_per_s"] / b["vehicle_steps_per_s"]
                      for b, f in zip(runs["bare"], runs["full"], strict=True)]  # fmt: skip
        out["e2e_ratio_vs_bare"] = round(statistics.median(per_repeat), 3)
        out["e2e_ratio_per_repeat"] = [round(r, 3) for r in per_repeat]
        out["pairs_per_step"] = round(runs["full"][-1]["pairs"] / runs["full"][-1]["steps"], 1)
    if "full" in modes and "ssm" in modes:
        out["ssm_speedup"] = round(rate["full"] / rate["ssm"], 3)
        out["ssm_over_full_memory"] = round(memory["ssm"] / memory["full"], 2)
    if "ssm" in modes and "bare" in modes:
        out["ssm_slowdown_vs_bare"] = round(rate["bare"] / rate["ssm"], 2)
    # What each adds to bare stepping, per vehicle-step: ssm_speedup is bounded by
    # SSM's own slowdown (full / ssm <= bare / ssm), so it cannot show by itself
    # whether risknet costs less than SSM does; these two figures can.
    # Paired as the ratio is: each repeat's own difference, then the median.
    for mode in ("ssm", "full"):
        if mode in modes and "bare" in modes:
            extra = statistics.median(
                1e6 * (1.0 / m["vehicle_steps_per_s"] - 1.0 / b["vehicle_steps_per_s"])
                for b, m in zip(runs["bare"], runs[mode], strict=True)
            )
            out[f"{mode}_added_us_per_vehicle_step"] = round(extra, 2)
    if "full" in modes and "ssm" in modes and "bare" in modes:
        ssm_us = out["ssm_added_us_per_vehicle_step"]
        out["full_over_ssm_added"] = (
            round(out["full_added_us_per_vehicle_step"] / ssm_us, 3) if ssm_us > 0 else None
        )
    if "full" in modes and "bare" in modes:
        out["full_over_bare_memory"] = round(memory["full"] / memory["bare"], 2)
    return out
