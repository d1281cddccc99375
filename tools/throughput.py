"""SUMO throughput per scenario family, with and without the risk engine and Parquet.

For each family at its default demand this runs, in fresh processes (libsumo
holds one simulation per process) and alternating, the same scenario, seed and
length twice over:

- ``bare``: the libsumo session alone, stepping with the same subscriptions
  and building the same Frames (the floor any co-simulation pays);
Both are timed from the scenario build (cached network) to SUMO's close.
- ``full``: ``risknet run`` as the CLI does it: neighbours, field, Parquet.

It prints vehicle-steps/s of both, their ratio, and agents and pairs per step.
Usage: ``python tools/throughput.py [--duration 120] [--repeats 2] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import tempfile
import time
from pathlib import Path

FAMILIES = ("highway", "intersection", "roundabout")


def _bare(family: str, seed: int, duration: float, step_length: float) -> dict:
    import sumo_scenarios
    from bridge.stepper import SumoSession, build_sumo_command

    with tempfile.TemporaryDirectory() as tmp:
        # Timed like a full run: scenario build (cached net), SUMO start, steps.
        t0 = time.perf_counter()
        built = sumo_scenarios.build(family, {}, seed, duration, tmp)
        command = build_sumo_command(
            net_file=str(built.net_file),
            route_files=tuple(map(str, built.route_files)),
            additional_files=tuple(map(str, built.additional_files)),
            scenario_options=tuple(built.sumo_options),
            step_length=step_length,
            seed=seed,
            duration=duration,
        )
        session = SumoSession(command, log_path=Path(tmp) / "sumo.log")
        session.start()
        agent_steps = steps = 0
        while session.last_time + 0.5 * step_length < duration:
            agent_steps += session.step().frame.n
            steps += 1
        session.close()
        wall = time.perf_counter() - t0
    return {"wall_s": wall, "agent_steps": agent_steps, "steps": steps, "pairs": 0}


def _full(family: str, seed: int, duration: float, step_length: float) -> dict:
    from bridge.run import RunSpec, execute_run

    with tempfile.TemporaryDirectory() as tmp:
        spec = RunSpec(family, seed=seed, duration=duration, step_length=step_length, out=tmp)
        t0 = time.perf_counter()
        summary = execute_run(spec)
        wall = time.perf_counter() - t0
    return {
        "wall_s": wall,
        "agent_steps": summary.agent_steps,
        "steps": summary.steps,
        "pairs": summary.pairs_scored,
        "engine_s": summary.engine_time_s,
        "sink_s": summary.sink_time_s,
    }


def _child(mode: str, family: str, seed: int, duration: float, step_length: float, queue):
    queue.put((_bare if mode == "bare" else _full)(family, seed, duration, step_length))


def measure(family: str, mode: str, seed: int, duration: float, step_length: float) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(mode, family, seed, duration, step_length, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=120.0)
    parser.add_argument("--step-length", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    # Build (and cache) every network first, so no timing includes netconvert.
    import sumo_scenarios

    with tempfile.TemporaryDirectory() as tmp:
        for family in FAMILIES:
            sumo_scenarios.build(family, {}, args.seed, 1.0, tmp)

    report = {}
    for family in FAMILIES:
        runs: dict[str, list[dict]] = {"bare": [], "full": []}
        for _ in range(args.repeats):
            for mode in ("bare", "full"):  # alternate, so drift hits both alike
                runs[mode].append(measure(family, mode, args.seed, args.duration, args.step_length))

        def rate(r):
            return r["agent_steps"] / r["wall_s"]

        bare = statistics.median(rate(r) for r in runs["bare"])
        full = statistics.median(rate(r) for r in runs["full"])
        last = runs["full"][-1]
        report[family] = {
            "bare_vehicle_steps_per_s": round(bare),
            "full_vehicle_steps_per_s": round(full),
            "full_over_bare": round(full / bare, 3),
            "agents_per_step": round(last["agent_steps"] / last["steps"], 1),
            "pairs_per_step": round(last["pairs"] / last["steps"], 1),
            "engine_share_of_full_wall": round(last["engine_s"] / last["wall_s"], 3),
            "parquet_share_of_full_wall": round(last["sink_s"] / last["wall_s"], 3),
        }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    header = (
        f"{'family':<13}{'bare veh-steps/s':>18}{'full veh-steps/s':>18}{'ratio':>8}"
        f"{'agents/step':>13}{'pairs/step':>12}{'engine':>8}{'parquet':>9}"
    )
    print(
        f"{args.duration:g} s simulated at {args.step_length:g} s steps, seed {args.seed}, "
        f"median of {args.repeats}"
    )
    print(header)
    for family, r in report.items():
        print(
            f"{family:<13}{r['bare_vehicle_steps_per_s']:>18,}{r['full_vehicle_steps_per_s']:>18,}"
            f"{r['full_over_bare']:>8.2f}{r['agents_per_step']:>13}{r['pairs_per_step']:>12}"
            f"{r['engine_share_of_full_wall']:>8.0%}{r['parquet_share_of_full_wall']:>9.0%}"
        )


if __name__ == "__main__":
    main()
