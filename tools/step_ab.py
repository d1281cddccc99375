"""Bare stepping, the run loop with SUMO's GIL-free step, and with the SWIG step.

Runs, alternating in fresh processes (``bridge.benchmarks.sumo.measure``), the
same scenario, seed and length three ways: ``bare`` (the libsumo session
alone), ``new`` (``risknet run`` as it runs by default: SUMO's step without the
GIL and the second thread, see bridge/sim/nogil_step.py and bridge/sim/finisher.py) and
``old`` (the same with ``RunSpec.release_gil`` False: the SWIG wrapper's step,
which holds the GIL, so the run is in effect one thread). Prints vehicle-steps/s
(medians), each loop's ratio to bare, the ratio of the loops, and the per-repeat
ratios.

Usage: ``python tools/step_ab.py [--family highway] [--e2e] [--repeats 4]
[--duration 60] [--no-zenoh]``; ``--e2e`` uses the benchmark's ~380-vehicle
highway (``HIGHWAY_400``) instead of the family's defaults.
"""

from __future__ import annotations

import argparse
import statistics

from bridge.benchmarks.sumo import HIGHWAY_400, measure

MODES = ("bare", "new", "old")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", default="highway")
    parser.add_argument("--e2e", action="store_true", help="the ~380-vehicle e2e highway")
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--no-zenoh", action="store_true")
    args = parser.parse_args()
    params = HIGHWAY_400 if args.e2e else {}
    rates: dict[str, list[float]] = {m: [] for m in MODES}
    for _ in range(args.repeats):
        for mode in MODES:
            result = measure(
                "bare" if mode == "bare" else "full",
                args.family,
                params,
                duration=args.duration,
                zenoh=not args.no_zenoh,
                release_gil=mode != "old",
            )
            rates[mode].append(result["vehicle_steps_per_s"])
    med = {m: statistics.median(v) for m, v in rates.items()}
    print(f"{args.family}{' (e2e)' if args.e2e else ''}, {args.repeats} alternating repeats")
    print("vehicle-steps/s: " + ", ".join(f"{m} {med[m]:,.0f}" for m in MODES))
    print(f"new/bare {med['new'] / med['bare']:.3f}  old/bare {med['old'] / med['bare']:.3f}  "
          f"new/old {med['new'] / med['old']:.2f}")  # fmt: skip
    for mode in ("new", "old"):
        per = [f / b for f, b in zip(rates[mode], rates["bare"], strict=True)]
        print(f"per repeat {mode}/bare: " + ", ".join(f"{r:.3f}" for r in per))


if __name__ == "__main__":
    main()
