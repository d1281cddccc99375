"""The cost of risk forecasting (paper eq. 26-30, ``bridge.sim.forecast``).

- :func:`forecast_runs`: ``risknet run --forecast`` on the ~380-vehicle highway
  with the learned predictor and with constant velocity, against bare libsumo
  stepping, alternating in fresh processes (``bridge.benchmarks.sumo.measure``),
  medians of vehicle-steps/s and their ratios;
- :func:`forecast_step_ms`: one forecast step on one core: the learned predictor
  for every agent and the forecast risk of every interacting pair (neighbours
  within the engine's radius), the median of ``repeats``; on a six-lane road at
  the engine benchmark's highway density (0.2 vehicles per metre, about 19 pairs
  per agent), and the same agents on a fifth of that road (a jam at highway
  speeds, about 95 pairs per agent) for the kernel's worst case.
"""

from __future__ import annotations

import statistics
import time

import numpy as np


def forecast_runs(duration: float = 60.0, repeats: int = 3) -> dict:
    from bridge.benchmarks.sumo import HIGHWAY_400, measure, pair_order

    modes = ("bare", "forecast_cv", "forecast_learned")
    rates: dict[str, list[float]] = {m: [] for m in modes}
    for repeat in range(repeats):
        for mode in pair_order(modes, repeat):
            result = measure(mode, "highway", HIGHWAY_400, duration=duration)
            rates[mode].append(result["vehicle_steps_per_s"])
    med = {m: statistics.median(v) for m, v in rates.items()}
    return {
        "forecast_sim_s": duration,
        "forecast_repeats": repeats,
        **{f"{m}_vehicle_steps_per_s": round(med[m]) for m in modes},
        "forecast_learned_ratio_vs_bare": round(med["forecast_learned"] / med["bare"], 3),
        "forecast_cv_ratio_vs_bare": round(med["forecast_cv"] / med["bare"], 3),
    }


def forecast_step_ms(agents: int = 1000, repeats: int = 5) -> dict:
    from bridge.benchmarks.engine import HIGHWAY_DENSITY_PER_M

    road_m = agents / HIGHWAY_DENSITY_PER_M
    step = _forecast_step(agents, repeats, road_m)
    dense = _forecast_step(agents, repeats, road_m / 5)
    return {
        f"forecast_step_ms_{agents}_agents": step["total_ms"],
        "forecast_predict_ms": step["predict_ms"],
        "forecast_risk_ms": step["risk_ms"],
        "forecast_pairs": step["pairs"],
        "forecast_modes": step["modes"],
        f"forecast_step_ms_{agents}_agents_dense": dense["total_ms"],
        "forecast_risk_ms_dense": dense["risk_ms"],
        "forecast_pairs_dense": dense["pairs"],
    }


def _forecast_step(agents: int, repeats: int, road_m: float) -> dict:
    import torch

    from bridge.benchmarks.predict import synthetic_frames
    from bridge.sim.forecast import Forecaster
    from risknet.config import EngineConfig
    from risknet.neighbors import interacting_pairs
    from risknet.probabilistic import forecast_risk

    threads = torch.get_num_threads()
    try:
        forecaster = Forecaster("learned", "highway")  # sets one thread, as in a run
        frames = synthetic_frames(agents, road_m=road_m)
        frame, engine = frames[-1], EngineConfig()
        pairs = interacting_pairs(frame, engine.neighbors)
        predict, risk = [], []
        for k in range(repeats + 1):
            t0 = time.perf_counter()
            forecast = forecaster(frames)
            t1 = time.perf_counter()
            forecast_risk(frame, pairs, forecast, engine.field, engine.forecast)
            t2 = time.perf_counter()
            if k:  # the first call warms up
                predict.append(t1 - t0)
                risk.append(t2 - t1)
    finally:
        torch.set_num_threads(threads)
    total = 1e3 * (np.asarray(predict) + np.asarray(risk))
    return {
        "total_ms": round(float(np.median(total)), 1),
        "predict_ms": round(1e3 * float(np.median(predict)), 1),
        "risk_ms": round(1e3 * float(np.median(risk)), 1),
        "pairs": int(pairs.size),
        "modes": int(forecast.modes),
    }
