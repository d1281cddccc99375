"""Inference latency of the trajectory predictor: all agents of one step, one CPU core.

``predict_latency()`` builds 3 s of 5 Hz Frames of a dense 200-agent scene (six
highway lanes, 1 km, 20-33 m/s, some lane changes), loads the shipped checkpoint
and times ``TrajectoryPredictor.predict`` for the whole step (feature building,
encoder, decoder, EKF, conversion back to the world frame): the median of
``repeats`` calls after two warm-up calls, with ``torch.set_num_threads(1)``.
"""

from __future__ import annotations

import time

import numpy as np


def synthetic_frames(
    agents: int = 200, steps: int = 15, dt: float = 0.2, seed: int = 0, road_m: float = 1000.0
):
    from risknet.frame import AgentKind, Frame

    rng = np.random.default_rng(seed)
    lanes = rng.integers(0, 6, agents)
    y0 = np.where(lanes < 3, -1.75 - 3.5 * lanes, 8.25 + 3.5 * (lanes - 3))
    direction = np.where(lanes < 3, 1.0, -1.0)
    x0 = rng.uniform(0, road_m, agents)
    speed = rng.uniform(20, 33, agents)
    lat = np.where(rng.random(agents) < 0.1, rng.choice([-1.0, 1.0], agents) * 0.8, 0.0)
    kind = np.where(rng.random(agents) < 0.2, AgentKind.TRUCK, AgentKind.CAR).astype(np.int8)
    frames = []
    for k in range(steps):
        t = k * dt
        x = x0 + direction * speed * t
        y = y0 + lat * t
        heading = np.where(direction > 0, 0.0, np.pi) + np.arctan2(lat, speed) * direction
        frames.append(
            Frame.from_kinematics(
                step=k,
                time=t,
                agent_id=np.array([f"a{i}" for i in range(agents)]),
                kind=kind,
                x=x,
                y=y,
                heading=heading,
                speed=np.hypot(speed, lat),
                length=np.where(kind == AgentKind.TRUCK, 14.0, 4.5),
                width=np.where(kind == AgentKind.TRUCK, 2.55, 1.8),
            )  # fmt: skip
        )
    return frames


def predict_latency(agents: int = 200, repeats: int = 20, checkpoint=None) -> dict:
    import torch

    from risknet.predict import TrajectoryPredictor

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        predictor = TrajectoryPredictor.load(checkpoint)
        frames = synthetic_frames(agents)
        for _ in range(2):
            predictor.predict(frames, family="highway")
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = predictor.predict(frames, family="highway")
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    ms = 1000.0 * np.asarray(times)
    return {
        f"predict_ms_{agents}_agents": float(np.median(ms)),
        "predict_ms_min": float(ms.min()),
        "predict_ms_p90": float(np.quantile(ms, 0.9)),
        "agents": agents,
        "modes": int(out.probabilities.shape[1]),
        "horizon_steps": int(out.positions.shape[2]),
        "threads": 1,
        "repeats": repeats,
    }


if __name__ == "__main__":
    import json

    print(json.dumps(predict_latency(), indent=2))
