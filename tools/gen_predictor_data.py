"""Generate the predictor's training data from tools/predictor-campaign.toml.

A stand-in for ``risknet campaign`` until it lands: one subprocess per run
(libsumo holds one simulation per process), one or two at a time.

    nice -n 10 python tools/gen_predictor_data.py [tools/predictor-campaign.toml] [--workers 1]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

_ONE_RUN = """
import json, sys
from pathlib import Path
import sumo_scenarios
from bridge.run import RunSpec, execute_run
job = json.loads(sys.argv[1])
params = sumo_scenarios.resolve_params(job["scenario"], job["params"])
spec = RunSpec(scenario=job["scenario"], params=params, seed=job["seed"],
               duration=job["duration"], step_length=job["step_length"], out=Path(job["out"]),
               events=tuple(job["events"]), run_id=job["run_id"])
s = execute_run(spec)
print(job["run_id"], s.status, f"{s.wall_time_s:.1f} s", flush=True)
"""


def jobs_from_campaign(path: Path) -> list[dict]:
    cfg = tomllib.loads(path.read_text())
    camp = cfg["campaign"]
    jobs = []
    for group in cfg["runs"]:
        for seed in group["seeds"]:
            tag = "ev" if group.get("events") else "plain"
            jobs.append(
                {
                    "scenario": group["scenario"],
                    "seed": int(seed),
                    "params": {k: str(v) for k, v in group.get("params", {}).items()},
                    "events": list(group.get("events", [])),
                    "duration": float(camp["duration"]),
                    "step_length": float(camp.get("step_length", 0.1)),
                    "out": camp["out"],
                    "run_id": f"{group['scenario']}-s{seed}-{tag}",
                }
            )
    return jobs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaign", nargs="?", default=str(Path(__file__).with_name("predictor-campaign.toml")))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", help="override the campaign's out folder")
    args = ap.parse_args()
    jobs = jobs_from_campaign(Path(args.campaign))
    if args.out:
        for job in jobs:
            job["out"] = args.out
    root = Path(jobs[0]["out"])
    done = set()
    if (root / "agents").exists():
        done = {p.name.removeprefix("run=") for p in (root / "agents").glob("scenario=*/run=*")}
    todo = [j for j in jobs if j["run_id"] not in done]
    print(f"{len(jobs)} runs in the campaign, {len(todo)} to do -> {root}", flush=True)

    def run(job: dict) -> int:
        proc = subprocess.run(
            [sys.executable, "-c", _ONE_RUN, json.dumps(job)], capture_output=True, text=True
        )
        tail = (proc.stdout.strip().splitlines() or [""])[-1]
        if proc.returncode:
            print(f"{job['run_id']} FAILED: {proc.stderr.strip().splitlines()[-1:]}", flush=True)
        else:
            print(tail, flush=True)
        return proc.returncode

    with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
        codes = list(pool.map(run, todo))
    return 1 if any(codes) else 0


if __name__ == "__main__":
    sys.exit(main())
