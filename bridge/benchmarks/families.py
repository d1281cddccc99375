"""Every scenario family against bare SUMO, the city at traffic scale, and start-up.

- :func:`ratio_by_family`: each family at its defaults, ``risknet run`` (all
  measures, Parquet, Zenoh) against bare libsumo stepping of the same scenario,
  seed and length, fresh processes, alternating, the median of each pair's own
  ratio (``e2e_ratio_by_family``);
- :func:`city_at_scale`: the city with thousands of road users at once: bare,
  SSM and full (``city_vehicles_per_step``, ``city_step_ms_full``,
  ``city_step_ms_bare``, what each adds per vehicle-step, memory);
- :func:`first_step_s`: ``risknet run`` of one step as a user types it, the
  whole process from exec to exit: an upper bound of the time from the start
  of the command to its first scored step.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bridge.benchmarks.sumo import compare, measure, pair_order

FAMILIES = ("highway", "intersection", "roundabout", "city")
#: ~5,000 road users at once (no pedestrians: the scale figure is about vehicles)
CITY_5K = {"size": 12, "block_length": 200.0, "demand": 5000, "pedestrians": False}
CITY_10K = {"size": 16, "block_length": 200.0, "demand": 10000, "pedestrians": False}


def ratio_by_family(duration: float, repeats: int, families=FAMILIES) -> dict:
    """Full over bare vehicle-steps/s per family at its defaults (the median of
    ``repeats`` alternating pairs' own ratios), and each repeat's ratio."""
    ratios, per_repeat, memory, vehicles = {}, {}, {}, {}
    for family in families:
        runs: dict[str, list[dict]] = {"bare": [], "full": []}
        for repeat in range(repeats):
            for mode in pair_order(("bare", "full"), repeat):
                runs[mode].append(measure(mode, family, {}, 1, duration))
        # paired, as bridge.benchmarks.sumo.compare: the median of each pair's own ratio
        paired = [f["vehicle_steps_per_s"] / b["vehicle_steps_per_s"]
                  for b, f in zip(runs["bare"], runs["full"], strict=True)]  # fmt: skip
        ratios[family] = round(statistics.median(paired), 3)
        per_repeat[family] = [round(r, 3) for r in paired]
        memory[family] = {m: round(max(r["peak_rss_mb"] for r in runs[m]), 1) for m in runs}
        last = runs["bare"][-1]
        vehicles[family] = round(last["agent_steps"] / max(last["steps"], 1), 1)
    return {
        "e2e_ratio_by_family": ratios,
        "e2e_ratio_by_family_per_repeat": per_repeat,
        "e2e_by_family_sim_s": duration,
        "e2e_by_family_agents_per_step": vehicles,
        "e2e_by_family_peak_rss_mb": memory,
        **{f"e2e_ratio_{family}": value for family, value in ratios.items()},
        # the peak of a full run over bare stepping, as full_over_bare_memory does for
        # the ~380-vehicle highway: the largest of a family's runs for each
        **{
            f"full_over_bare_memory_{family}": round(m["full"] / m["bare"], 2)
            for family, m in memory.items()
        },
    }


def city_at_scale(duration: float, repeats: int, params=None, prefix: str = "city") -> dict:
    """Bare, SSM and full runs of a large city (``params``, default :data:`CITY_5K`)."""
    params = dict(CITY_5K if params is None else params)
    modes = ("bare", "ssm", "full") if prefix == "city" else ("bare", "full")
    got = compare("city", params, 1, duration, 0.1, repeats, modes)
    per_step = got["e2e_vehicles_per_step"]
    out = {
        f"{prefix}_params": params,
        f"{prefix}_sim_s": duration,
        f"{prefix}_vehicles_per_step": per_step,
        f"{prefix}_pairs_per_step": got.get("pairs_per_step"),
        f"{prefix}_e2e_ratio_vs_bare": got["e2e_ratio_vs_bare"],
        f"{prefix}_e2e_ratio_per_repeat": got["e2e_ratio_per_repeat"],
    }
    for mode in modes:
        # wall time per step, start-up included (spread over the run's steps)
        out[f"{prefix}_step_ms_{mode}"] = round(
            1e3 * per_step / got[f"{mode}_vehicle_steps_per_s"], 2
        )
        out[f"{prefix}_{mode}_peak_rss_mb"] = got[f"{mode}_peak_rss_mb"]
    out[f"{prefix}_full_over_bare_memory"] = round(
        got["full_peak_rss_mb"] / got["bare_peak_rss_mb"], 2
    )
    if "ssm" in modes:
        out["city_full_added_us_per_vehicle_step"] = got["full_added_us_per_vehicle_step"]
        out["city_ssm_added_us_per_vehicle_step"] = got["ssm_added_us_per_vehicle_step"]
        out["city_full_over_ssm_added"] = _over(
            got["full_added_us_per_vehicle_step"], got["ssm_added_us_per_vehicle_step"]
        )
    return out


def _over(full_us: float, ssm_us: float) -> float | None:
    """What risknet adds over what SSM adds (None when SSM adds nothing measurable)."""
    return round(full_us / ssm_us, 3) if ssm_us > 0 else None


def first_step_s(repeats: int, family: str = "intersection") -> dict:
    """Median wall time of ``risknet run FAMILY --duration 0.1`` (one step, Zenoh on, as
    typed), after one warm-up run that fills the network and kernel caches. The bench
    has written the bytecode before any section (``compile_bytecode``)."""
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats + 1):
            out = Path(tmp) / f"run{k}"
            command = [sys.executable, "-m", "bridge.cli", "run", family, "--duration", "0.1",
                       "--no-progress", "--out", str(out)]  # fmt: skip
            t0 = time.perf_counter()
            proc = subprocess.run(command, capture_output=True, text=True, timeout=300)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"risknet run failed: {proc.stderr.strip()[-500:]}")
            if k:  # the first run warms the caches
                times.append(wall)
    return {
        "first_step_s": round(statistics.median(times), 3),
        "first_step_s_runs": [round(t, 3) for t in times],
        "first_step_scenario": family,
    }
