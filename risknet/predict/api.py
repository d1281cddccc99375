"""The Python API: recent Frames in, per agent L modes over the horizon out.

    from risknet.predict import TrajectoryPredictor
    predictor = TrajectoryPredictor.load()            # the shipped checkpoint
    forecast = predictor.predict(frames, family="highway")
    forecast.positions      # [N, L, 25, 2] world frame, m, t + 0.2 s ... t + 5 s
    forecast.covariances    # [N, L, 25, 2, 2] m^2
    forecast.probabilities  # [N, L]

``frames`` are the recent Frames of one scene, oldest first, at any step length
that lands on the 0.2 s grid (0.1 s or 0.2 s steps); the last one is the
prediction time t. Every agent of the last frame is predicted, all in one batch;
an agent missing from an earlier frame is masked there, as in training. The Frame
carries no lateral lane position, so the lane-offset feature is "unknown" unless
``lane_offsets`` (one array ``[N]`` per frame, NaN where unknown) is given; the
model was trained with that feature hidden on a quarter of the agents.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from risknet.frame import Frame
from risknet.predict import checkpoint
from risknet.predict.dataset import (
    DT,
    MAX_HISTORY,
    R_AX,
    R_AY,
    R_HEAD,
    R_LKNOWN,
    R_LOFF,
    R_PRESENT,
    R_VX,
    R_VY,
    R_X,
    R_Y,
    RAW,
    family_config,
    scene_nodes,
)
from risknet.predict.forecast import Forecast


def _history_frames(frames: Sequence[Frame]) -> list[Frame | None]:
    """The frames at t - k * 0.2 s for k = 14 .. 0 (None where the history has a gap)."""
    by_tick = {}
    t_last = frames[-1].time
    for f in frames:
        k = (t_last - f.time) / DT
        if abs(k - round(k)) < 1e-3 and 0 <= round(k) < MAX_HISTORY:
            by_tick[int(round(k))] = f
    return [by_tick.get(k) for k in range(MAX_HISTORY - 1, -1, -1)]


def scene_from_frames(frames: Sequence[Frame], family: str | None = None, lane_offsets=None):
    """``(raw [N, 15, C], kind [N], neighbours [N, 11], bandwidth [N], seen [N])`` for the
    last frame's agents; ``seen``: on how many of the 15 history steps each one appears
    (before the family's history cut)."""
    if not frames:
        raise ValueError("predict needs at least one Frame")
    last = frames[-1]
    n = last.n
    raw = np.zeros((n, MAX_HISTORY, len(RAW)), dtype=np.float32)
    hist = _history_frames(frames)
    # every history frame's row in the last frame (-1: gone since), from one
    # factorisation of all their ids together (as Python strings: a Frame's ids are
    # str, in an object or a unicode array); the last frame is the history's last
    used = [f for f in hist if f is not None]
    codes, uniques = pd.factorize(
        np.concatenate([np.asarray(f.agent_id, dtype=object) for f in used])
    )
    row_of_code = np.full(len(uniques), -1, dtype=np.int64)
    row_of_code[codes[len(codes) - n :]] = np.arange(n)
    ends = np.cumsum([f.n for f in used])
    frame_rows = {
        id(f): row_of_code[codes[end - f.n : end]] for f, end in zip(used, ends, strict=True)
    }
    offsets = {}
    if lane_offsets is not None:
        offsets = {
            id(f): np.asarray(o, dtype=np.float64)
            for f, o in zip(frames, lane_offsets, strict=True)
        }
    for s, f in enumerate(hist):
        if f is None:
            continue
        cols = frame_rows[id(f)]
        ok = cols >= 0
        c = cols[ok]
        raw[c, s, R_X], raw[c, s, R_Y] = f.x[ok], f.y[ok]
        raw[c, s, R_VX], raw[c, s, R_VY] = f.vx[ok], f.vy[ok]
        raw[c, s, R_HEAD] = f.heading[ok]
        raw[c, s, R_AX] = f.accel[ok] * np.cos(f.heading[ok])
        raw[c, s, R_AY] = f.accel[ok] * np.sin(f.heading[ok])
        raw[c, s, R_PRESENT] = 1.0
        o = offsets.get(id(f))
        if o is not None:
            known = np.isfinite(o[ok])
            raw[c, s, R_LOFF] = np.where(known, o[ok], 0.0)
            raw[c, s, R_LKNOWN] = known
    # acceleration from the 5 Hz velocity difference where both steps exist (as in training)
    both = (raw[:, 1:, R_PRESENT] > 0) & (raw[:, :-1, R_PRESENT] > 0)
    for v, a in ((R_VX, R_AX), (R_VY, R_AY)):
        diff = (raw[:, 1:, v] - raw[:, :-1, v]) / DT
        raw[:, 1:, a] = np.where(both, diff, raw[:, 1:, a])
    seen = raw[:, :, R_PRESENT].sum(axis=1).astype(np.int64)
    cfg = family_config(family or "")
    raw, nb = scene_nodes(raw, cfg)
    bandwidth = np.full(n, cfg.bandwidth_m, np.float32)
    return raw, last.kind.astype(np.int64), nb, bandwidth, seen


class TrajectoryPredictor:
    """A loaded checkpoint; ``predict`` is batched over all agents of a step."""

    def __init__(self, model, baseline_cov=None, card: dict | None = None) -> None:
        self.model = model.eval()
        self.baseline_cov = baseline_cov
        self.card = card or {}

    @classmethod
    def load(cls, path: str | Path | None = None) -> TrajectoryPredictor:
        model, baseline_cov, card = checkpoint.load(path)
        return cls(model, baseline_cov, card)

    @property
    def modes(self) -> int:
        return self.model.cfg.modes

    @torch.inference_mode()
    def predict(
        self, frames: Sequence[Frame], family: str | None = None, lane_offsets=None
    ) -> Forecast:
        raw, kind, nb, bw, seen = scene_from_frames(frames, family, lane_offsets)
        last = frames[-1]
        n, c = raw.shape[0], self.model.cfg
        if n == 0:
            z = np.zeros
            return Forecast(
                last.agent_id, last.time, DT * np.arange(1, c.horizon + 1),
                z((0, c.modes, c.horizon, 2)), z((0, c.modes, c.horizon, 2, 2)), z((0, c.modes)),
                seen,
            )  # fmt: skip
        raw_t = torch.from_numpy(raw)
        pos, cov, logits = self.model(
            raw_t, torch.from_numpy(kind), torch.from_numpy(nb), torch.from_numpy(bw),
            torch.arange(n),
        )  # fmt: skip
        # target frame -> world frame, element by element (R p + x_t and R C R^T with
        # R the rotation by the heading at t; a stack of 2 x 2 products costs more)
        psi = raw[:, -1, R_HEAD].astype(np.float64)
        cs, sn = np.cos(psi)[:, None, None], np.sin(psi)[:, None, None]
        p = pos.numpy().astype(np.float64)
        px, py = p[..., 0], p[..., 1]
        world = np.empty_like(p)
        world[..., 0] = cs * px - sn * py + raw[:, None, None, -1, R_X]
        world[..., 1] = sn * px + cs * py + raw[:, None, None, -1, R_Y]
        cv = cov.numpy().astype(np.float64)
        a, b, d = cv[..., 0, 0], cv[..., 0, 1], cv[..., 1, 1]
        cc, ss, cs2 = cs * cs, sn * sn, cs * sn
        world_cov = np.empty_like(cv)
        world_cov[..., 0, 0] = cc * a - 2.0 * cs2 * b + ss * d
        world_cov[..., 1, 1] = ss * a + 2.0 * cs2 * b + cc * d
        world_cov[..., 0, 1] = world_cov[..., 1, 0] = cs2 * (a - d) + (cc - ss) * b
        return Forecast(
            agent_id=last.agent_id,
            time=float(last.time),
            horizon_s=DT * np.arange(1, c.horizon + 1),
            positions=world,
            covariances=world_cov,
            probabilities=torch.softmax(logits, -1).numpy().astype(np.float64),
            history_steps=seen,
        )
