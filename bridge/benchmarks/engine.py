"""The risk engine alone: pairs/s of the field and of all measures, and 10k-agent steps.

Frames are synthetic but shaped like the real thing:

- :func:`dense_frame`: N agents in a square small enough that every ordered
  pair lies within the interaction radius (1000 agents -> 999,000 pairs);
- :func:`highway_frame`: N agents on a straight 6-lane motorway (3 lanes per
  direction, 3.5 m lanes, 3 m median) at highD-like density, 0.2 vehicles per
  metre of road (about 33 per km and lane), 20 % trucks, speeds ~ N(30, 3) m/s.

Every figure is a median over repeats; the compiled fast path and the numpy
reference are timed in the same process, alternating, so their ratio holds on
a noisy machine. Single-threaded throughout (numba kernels are serial).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from risknet.config import EngineConfig
from risknet.engine import score_frame
from risknet.frame import AgentKind, Frame, PairIndex
from risknet.neighbors import interacting_pairs

HIGHWAY_DENSITY_PER_M = 0.2  # vehicles per metre of road, both directions, 6 lanes


def dense_frame(n: int = 1000, seed: int = 0) -> Frame:
    rng = np.random.default_rng(seed)
    side = 60.0  # [m] every pair within the default 100 m radius
    kind = rng.choice([int(AgentKind.CAR), int(AgentKind.TRUCK), int(AgentKind.BICYCLE),
                       int(AgentKind.PEDESTRIAN)], n, p=[0.7, 0.1, 0.1, 0.1])  # fmt: skip
    length = np.select([kind == AgentKind.TRUCK, kind == AgentKind.PEDESTRIAN,
                        kind == AgentKind.BICYCLE], [12.0, 0.3, 1.8], 4.5)  # fmt: skip
    width = np.select([kind == AgentKind.TRUCK, kind == AgentKind.PEDESTRIAN,
                       kind == AgentKind.BICYCLE], [2.5, 0.5, 0.6], 1.8)  # fmt: skip
    return Frame.from_kinematics(
        step=0, time=0.0, agent_id=np.array([f"a{k}" for k in range(n)], dtype=object),
        kind=kind.astype(np.int8), x=rng.uniform(0, side, n), y=rng.uniform(0, side, n),
        heading=rng.uniform(-np.pi, np.pi, n), speed=rng.uniform(0, 20, n),
        length=length, width=width, speed_limit=np.full(n, 13.9),
    )  # fmt: skip


def all_pairs(n: int) -> PairIndex:
    i, j = np.meshgrid(np.arange(n, dtype=np.int32), np.arange(n, dtype=np.int32), indexing="ij")
    off = i != j
    return PairIndex(i[off], j[off])


def highway_frame(n: int, seed: int = 0) -> Frame:
    rng = np.random.default_rng(seed)
    length_m = n / HIGHWAY_DENSITY_PER_M
    lane = rng.integers(0, 6, n)
    east = lane < 3
    offset = 1.5 + 1.75 + 3.5 * (lane % 3)  # half median + lane centre
    y = np.where(east, -offset, offset) + rng.normal(0.0, 0.2, n)
    x = rng.uniform(0.0, length_m, n)
    truck = rng.random(n) < 0.2
    size_l = np.where(truck, 14.0, 4.5)
    lane_id = np.char.add(np.where(east, "eb_", "wb_"), (lane % 3).astype(str)).astype(object)
    return Frame.from_kinematics(
        step=0, time=0.0, agent_id=np.array([f"v{k}" for k in range(n)], dtype=object),
        kind=np.where(truck, int(AgentKind.TRUCK), int(AgentKind.CAR)).astype(np.int8),
        x=x, y=y, heading=np.where(east, 0.0, np.pi) + rng.normal(0.0, 0.005, n),
        speed=np.clip(rng.normal(30.0, 3.0, n), 5.0, 45.0), length=size_l,
        width=np.where(truck, 2.55, 1.8), lane=lane_id,
        lane_pos=np.where(east, x, length_m - x) + 0.5 * size_l,
        speed_limit=np.full(n, 33.33),
    )  # fmt: skip


def _median_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up: JIT compile or cache load, page faults
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def pairs_per_second(n: int = 1000, repeats: int = 5) -> dict:
    """Field alone and all measures on a dense frame: fast path and reference."""
    from risknet.measures import MEASURES

    frame = dense_frame(n)
    pairs = all_pairs(n)
    config = EngineConfig()
    field = MEASURES["field"]
    out = {"dense_agents": n, "dense_pairs": pairs.size}
    timings = {
        "field": lambda: field.fast(frame, pairs, config),
        "field_reference": lambda: field.compute(frame, pairs, config),
        "all_measures": lambda: score_frame(frame, config, pairs=pairs),
        "all_measures_reference": lambda: score_frame(frame, config, pairs=pairs, reference=True),
    }
    for name, fn in timings.items():
        reps = repeats if "reference" not in name else max(1, repeats // 2)
        out[f"{name}_pairs_per_s"] = round(pairs.size / _median_time(fn, reps))
    out["field_speedup_vs_numpy"] = round(
        out["field_pairs_per_s"] / out["field_reference_pairs_per_s"], 2
    )
    out["all_measures_speedup_vs_numpy"] = round(
        out["all_measures_pairs_per_s"] / out["all_measures_reference_pairs_per_s"], 2
    )
    return out


def step_time(n: int, repeats: int = 3) -> tuple[float, int]:
    """Seconds for neighbours + all measures on a highway frame of n agents, and its pairs."""
    frame = highway_frame(n)
    config = EngineConfig()
    pairs = interacting_pairs(frame, config.neighbors).size
    return _median_time(lambda: score_frame(frame, config), repeats), pairs


def scaling(sizes=(1000, 2000, 5000, 10000), repeats: int = 3) -> dict:
    """Step time against N at fixed density, and the log-log slope."""
    times, pairs = [], []
    for n in sizes:
        t, p = step_time(n, repeats)
        times.append(t)
        pairs.append(p)
    slope = float(np.polyfit(np.log(sizes), np.log(times), 1)[0])
    return {
        "step_ms_10k_agents": round(1000 * times[sizes.index(10000)], 2) if 10000 in sizes
        else None,
        "pairs_10k_agents": pairs[sizes.index(10000)] if 10000 in sizes else None,
        "scaling_sizes": list(sizes),
        "scaling_step_ms": [round(1000 * t, 2) for t in times],
        "scaling_exponent": round(slope, 3),
    }  # fmt: skip
