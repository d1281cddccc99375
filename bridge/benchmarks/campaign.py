"""Campaign throughput: wall time of the same 4-run campaign on 1 and on 2 local workers.

``campaign_speedup()`` returns ``{"campaign_speedup_2w": wall(1 worker) / wall(2 workers),
...}``. Worker processes are spawned, so call it from a script or ``python -m
bridge.benchmarks.campaign``, not from ``python -`` (spawn re-imports ``__main__``).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path


def campaign_speedup(
    duration: float = 60.0, scenario: str = "highway", runs: int = 4, workers: int = 2
) -> dict:
    """Run one ``runs``-run campaign (seeds 1..runs, ``duration`` simulated s each) with 1
    worker, then with ``workers``, each into a fresh dataset root, on a warm network cache."""
    import sumo_scenarios
    from bridge.campaign.runner import run_campaign
    from bridge.campaign.spec import load_campaign

    with tempfile.TemporaryDirectory(prefix="risknet-bench-campaign-") as tmp:
        tmp = Path(tmp)
        # Build the network once up front so neither timing pays for netconvert.
        sumo_scenarios.build(scenario, {}, 1, duration, tmp / "warm")
        source = tmp / "bench.toml"
        source.write_text(
            f'name = "bench"\nduration = {float(duration)}\n'
            f"seeds = {{ start = 1, count = {int(runs)} }}\n\n"
            f'[[matrix]]\nscenario = "{scenario}"\n',
            encoding="utf-8",
        )
        campaign = load_campaign(source)
        walls = {}
        load_before = os.getloadavg()[0]
        for n in (1, workers):
            t0 = time.perf_counter()
            result = run_campaign(campaign, tmp / f"out-{n}w", workers=n)
            walls[n] = time.perf_counter() - t0
            if result.failed:
                raise RuntimeError(f"benchmark campaign had failed runs: {result.failed}")
    return {
        f"campaign_speedup_{workers}w": walls[1] / walls[workers],
        "campaign_wall_1w_s": walls[1],
        f"campaign_wall_{workers}w_s": walls[workers],
        "campaign_runs": runs,
        "campaign_run_sim_s": duration,
        "campaign_scenario": scenario,
        # other work on the machine makes the speed-up meaningless: say how busy it was
        "load_avg_1m_before": load_before,
        "load_avg_1m_after": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }


if __name__ == "__main__":
    print(json.dumps(campaign_speedup(), indent=2))
