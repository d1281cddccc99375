"""Validate every event kind against a control run: fire rate and conflict rate per kind.

For each kind and each seed this runs the scenario twice with real SUMO:
once with the event at its default parameters and once without it (the
control: same family, parameters and seed, so the same demand and, until the
event's first command, the same traffic). For every event that fired:

- window W = [start_time, end_time] of the event (from the events table);
- event run: the actor-target pair's minimum 2-D box gap and minimum 2-D
  TTC over W (events table) and whether SUMO reported a collision between them;
- control run: the same pair (same vehicle ids) at the same steps of W,
  minima computed the same way from the control's agents table
  (bridge.events.geometry.pair_minima); a pair that never coexists in W
  (e.g. the pedestrian an event creates) has minima +inf.

A fired event reaches a **conflict** if SUMO reports an actor-target
collision, or its minimum TTC is at most 3 s and below the control's, or its
minimum gap is at most 0.5 m and below the control's. It is **severe** if it
is a collision or its minimum TTC is at most 1.5 s (below the control's).

Usage: python tools/event_validation.py [--seeds 10] [--workers 2] [--out DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import shutil
import sys
import tempfile
import time
from pathlib import Path

TTC_CONFLICT_S = 3.0
TTC_SEVERE_S = 1.5
GAP_CONFLICT_M = 0.5

#: (label, family, scenario params, event kind, duration s)
CASES = [
    ("cut_in", "highway", {}, "cut_in", 60.0),
    ("side_merge", "highway", {}, "side_merge", 90.0),
    ("rear_cut_in", "highway", {}, "rear_cut_in", 60.0),
    ("blocked_lane_change", "highway", {}, "blocked_lane_change", 60.0),
    ("hard_brake", "highway", {}, "hard_brake", 60.0),
    ("failed_yield (intersection, priority)", "intersection", {}, "failed_yield", 90.0),
    (
        "failed_yield (intersection, signal: turn)",
        "intersection",
        {"control": "signal"},
        "failed_yield",
        90.0,
    ),
    ("red_light_run", "intersection", {"control": "signal"}, "red_light_run", 90.0),
    ("pedestrian_emergence", "intersection", {}, "pedestrian_emergence", 90.0),
    ("failed_yield (roundabout)", "roundabout", {}, "failed_yield", 60.0),
]


def _job(args):
    family, params, seed, duration, event, out = args
    from bridge.sim.run import execute_run
    from bridge.sim.spec import RunSpec

    spec = RunSpec(
        family,
        params=dict(params),
        seed=seed,
        duration=duration,
        out=Path(out),
        run_id=None,
        events=(event,) if event else (),
    )
    summary = execute_run(spec)
    return summary.run_id


def _read(root: Path, table: str, run_id: str):
    import pyarrow.dataset as ds

    part = root / table
    return (
        ds.dataset(part, format="parquet", partitioning="hive")
        .to_table(filter=ds.field("run") == run_id)
        .to_pandas()
    )


def evaluate(root: Path, event_run: str, control_run: str) -> dict:
    from bridge.events.geometry import pair_minima

    ev = _read(root, "events", event_run).to_dict("records")[0]
    out = {"fired": ev["status"] == "fired", "reason": ev["reason"], "kind": ev["kind"]}
    if not out["fired"]:
        return out
    t0, t1 = ev["start_time"], ev["end_time"]
    control_agents = _read(root, "agents", control_run)
    ctrl = pair_minima(control_agents, ev["actor"], ev["target"], t0, t1)
    gap_e = ev["min_gap"] if ev["min_gap"] is not None else math.inf
    ttc_e = (
        ev["min_ttc"] if ev["min_ttc"] is not None and not math.isnan(ev["min_ttc"]) else math.inf
    )
    if isinstance(gap_e, float) and math.isnan(gap_e):
        gap_e = math.inf
    collision = bool(ev["collision"])
    conflict = (
        collision
        or (ttc_e <= TTC_CONFLICT_S and ttc_e < ctrl["min_ttc"])
        or (gap_e <= GAP_CONFLICT_M and gap_e < ctrl["min_gap"])
    )
    severe = collision or (ttc_e <= TTC_SEVERE_S and ttc_e < ctrl["min_ttc"])
    out.update(
        collision=collision,
        conflict=bool(conflict),
        severe=bool(severe),
        ttc=ttc_e,
        gap=gap_e,
        ctrl_ttc=ctrl["min_ttc"],
        ctrl_gap=ctrl["min_gap"],
        ctrl_steps=ctrl["steps"],
    )
    return out


def _fmt(x: float) -> str:
    return "inf" if not math.isfinite(x) else f"{x:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeds 1..N per kind (default 10)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", help="dataset folder to keep (default: a temporary one)")
    ap.add_argument("--only", action="append", help="only cases whose label starts with this")
    ap.add_argument("--json", action="store_true", help="print the results as JSON too")
    args = ap.parse_args(argv)
    cases = [c for c in CASES if not args.only or any(c[0].startswith(o) for o in args.only)]
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="risknet-events-"))
    seeds = list(range(1, args.seeds + 1))
    controls = sorted({(fam, json.dumps(p, sort_keys=True), dur) for _, fam, p, _, dur in cases})
    jobs, keys = [], []
    for fam, pj, dur in controls:
        for seed in seeds:
            jobs.append((fam, json.loads(pj), seed, dur, None, str(root)))
            keys.append(("control", fam, pj, dur, seed))
    for label, fam, p, kind, dur in cases:
        for seed in seeds:
            jobs.append((fam, p, seed, dur, kind, str(root)))
            keys.append(("event", label, seed))
    started = time.perf_counter()
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers, maxtasksperchild=1) as pool:
        run_ids = pool.map(_job, jobs, chunksize=1)
    ids = dict(zip(keys, run_ids, strict=True))
    results = {}
    for label, fam, p, _kind, dur in cases:
        pj = json.dumps(p, sort_keys=True)
        results[label] = [
            evaluate(root, ids[("event", label, s)], ids[("control", fam, pj, dur, s)])
            for s in seeds
        ]
    wall = time.perf_counter() - started
    n = len(seeds)
    print(
        f"Event validation: {n} seeds per kind, default parameters, each against a control "
        f"run with the same seed ({len(jobs)} SUMO runs, {wall:.0f} s wall)"
    )
    print(
        "| event kind | fired | conflict (of fired) | severe (of fired) | collisions "
        "| median min TTC event / control [s] | median min gap event / control [m] |"
    )
    print("|---|---|---|---|---|---|---|")
    ok = True
    for label, rows in results.items():
        fired = [r for r in rows if r["fired"]]
        conflicts = sum(r["conflict"] for r in fired)
        severe = sum(r["severe"] for r in fired)
        coll = sum(r["collision"] for r in fired)

        def med(key, rows=fired):
            vals = sorted(r[key] for r in rows)
            return vals[len(vals) // 2] if vals else math.nan

        print(
            f"| {label} | {len(fired)}/{n} | {conflicts}/{len(fired)} | {severe}/{len(fired)} "
            f"| {coll} | {_fmt(med('ttc'))} / {_fmt(med('ctrl_ttc'))} "
            f"| {_fmt(med('gap'))} / {_fmt(med('ctrl_gap'))} |"
        )
        ok &= len(fired) >= math.ceil(0.9 * n) and conflicts == len(fired)
    for label, rows in results.items():
        for seed, r in zip(seeds, rows, strict=True):
            if not r["fired"]:
                print(f"  {label} seed {seed}: skipped: {r['reason']}")
            elif not r["conflict"]:
                print(
                    f"  {label} seed {seed}: no conflict: TTC {_fmt(r['ttc'])} s "
                    f"(control {_fmt(r['ctrl_ttc'])}), gap {_fmt(r['gap'])} m "
                    f"(control {_fmt(r['ctrl_gap'])})"
                )
    if args.json:
        print(json.dumps(results, default=str))
    if not args.out:
        shutil.rmtree(root, ignore_errors=True)
    print(
        "PASS" if ok else "FAIL: a kind fired in fewer than 90 % or a fired event had no conflict"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
