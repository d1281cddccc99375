"""SUMO throughput per scenario family, with and without the risk engine and Parquet.

For each family at its default demand this runs, in fresh processes and
alternating, the same scenario, seed and length (``bridge.benchmarks.sumo``):

- ``bare``: the libsumo session alone, stepping with the same subscriptions
  and building the same Frames (the floor any co-simulation pays);
- ``full``: ``risknet run`` as the CLI runs it, with Zenoh off: neighbours,
  the field and every baseline, Parquet.

It prints vehicle-steps/s of both, their ratio, and agents and pairs per step.
Usage: ``python tools/throughput.py [--duration 120] [--repeats 2] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile

from bridge.benchmarks.sumo import measure

FAMILIES = ("highway", "intersection", "roundabout", "city")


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
                runs[mode].append(
                    measure(mode, family, {}, args.seed, args.duration, args.step_length,
                            zenoh=False)
                )  # fmt: skip
        bare = statistics.median(r["vehicle_steps_per_s"] for r in runs["bare"])
        full = statistics.median(r["vehicle_steps_per_s"] for r in runs["full"])
        last = runs["full"][-1]
        report[family] = {
            "bare_vehicle_steps_per_s": round(bare),
            "full_vehicle_steps_per_s": round(full),
            "full_over_bare": round(full / bare, 3),
            "agents_per_step": round(last["agent_steps"] / last["steps"], 1),
            "pairs_per_step": round(last["pairs"] / last["steps"], 1),
        }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{args.duration:g} s simulated at {args.step_length:g} s steps, seed {args.seed}, "
          f"median of {args.repeats}")  # fmt: skip
    print(f"{'family':<13}{'bare veh-steps/s':>18}{'full veh-steps/s':>18}{'ratio':>8}"
          f"{'agents/step':>13}{'pairs/step':>12}")  # fmt: skip
    for family, r in report.items():
        print(f"{family:<13}{r['bare_vehicle_steps_per_s']:>18,}"
              f"{r['full_vehicle_steps_per_s']:>18,}{r['full_over_bare']:>8.2f}"
              f"{r['agents_per_step']:>13}{r['pairs_per_step']:>12}")  # fmt: skip


if __name__ == "__main__":
    main()
