"""The live-publishing measurements alone (``risknet bench --only zenoh`` runs them too).

Usage: ``python tools/zenoh_bench.py [--quick] [--only latency|throughput|slow]
[--scenario highway]``; prints one JSON object.
"""

from __future__ import annotations

import argparse
import json

from bridge.benchmarks.zenoh import latency, slow_subscriber, throughput


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer messages, shorter runs")
    p.add_argument("--only", choices=("latency", "throughput", "slow"), action="append")
    p.add_argument("--scenario", default="highway")
    args = p.parse_args()
    only = set(args.only or ("latency", "throughput", "slow"))
    out = {}
    if "latency" in only:
        out["latency"] = latency(messages=50 if args.quick else 300)
    if "throughput" in only:
        out["throughput"] = throughput(seconds=1.5 if args.quick else 3.0)
    if "slow" in only:
        out["slow_subscriber"] = slow_subscriber(
            scenario=args.scenario,
            duration=20.0 if args.quick else 60.0,
            repeats=1 if args.quick else 3,
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
