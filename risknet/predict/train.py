"""Training the predictor on a dataset folder, split by seed (never by sample).

Loss: eq. (25), the mixture NLL summed over the horizon, after a
winner-takes-all warm-up (the first ``warmup`` share of training) that keeps the
modes apart. Adam with a cosine learning-rate decay over the training progress
(batches done / planned, or time spent / ``max_minutes`` when that is larger, so a
time-capped run still ends at a low rate), gradient clipping at 1.0. Model
selection uses the validation seeds only (best validation ANLL), never the test
seeds. Then the calibration stage (``calibrate``, ``TrainConfig.calibration_*``):
a few more batches with a coverage term for the most probable mode's ellipses,
keeping the state whose validation coverage is closest to nominal; and last one
covariance scale fitted on the validation seeds. Single-threaded by default (the
machine is shared) and deterministic for a given seed: the same data, seed and
thread count give the same checkpoint, as long as no ``max_minutes`` cap is set (a
cap makes the schedule follow the wall clock).

Augmentation: the lane-offset feature is hidden (flag 0) on a random 25 % of
nodes, so the model also works where no lane geometry is known (the Python API
on raw Frames).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from risknet.predict import checkpoint, metrics
from risknet.predict.config import ModelConfig, TrainConfig
from risknet.predict.dataset import (
    R_LKNOWN,
    R_LOFF,
    SceneSet,
    describe,
    load_scenes,
    parse_seeds,
)
from risknet.predict.evaluate import fit_baseline_covariance, iter_batches, predict_scenes, tables
from risknet.predict.losses import coverage_loss, mahalanobis_sq, mixture_nll, winner_takes_all
from risknet.predict.model import Predictor, batch_tensors


@dataclass
class EpochReport:
    epoch: int
    train_loss: float
    val: dict
    seconds: float
    phase: str


def _hide_lane(raw: np.ndarray, rng: np.random.Generator, share: float) -> np.ndarray:
    if share <= 0:
        return raw
    hide = rng.random(raw.shape[0]) < share
    raw = raw.copy()
    raw[hide, :, R_LOFF] = 0.0
    raw[hide, :, R_LKNOWN] = 0.0
    return raw


def validate(model: Predictor, scenes: SceneSet, baseline_cov: torch.Tensor) -> dict:
    pred = predict_scenes(model, scenes)
    res = tables(pred, baseline_cov)["overall"]
    keep = ("ade", "fde", "anll", "fnll", "min_fde", "in_1sigma", "in_2sigma")
    out = {k: res["model"][k] for k in keep}
    out["cv_fde"] = res["constant_velocity"]["fde"]
    return out


def cov_scale_for(m2: torch.Tensor) -> float:
    """The factor s on a covariance that brings the shares of squared Mahalanobis
    distances ``m2`` (under the unscaled covariance) inside the 1- and 2-sigma
    ellipses closest to nominal: the smallest worse-of-the-two deviation, on a log
    grid from 1/10 to 10. Scaling the covariance by s divides m2 by s."""
    m2 = m2.flatten()
    best = (math.inf, 1.0)
    for s in np.exp(np.linspace(math.log(0.1), math.log(10.0), 241)):
        c1 = float((m2 <= s).float().mean())
        c2 = float((m2 <= 4.0 * s).float().mean())
        dev = max(abs(c1 - metrics.NOMINAL_1SIGMA), abs(c2 - metrics.NOMINAL_2SIGMA))
        if dev < best[0]:
            best = (dev, float(s))
    return round(best[1], 4)


def calibration_shares(model: Predictor, scenes: SceneSet) -> dict:
    """The most probable mode's 1- and 2-sigma shares on ``scenes`` (the validation
    seeds) under the covariance scale ``cov_scale_for`` fits to them, the worse of
    their two deviations from nominal, and the FDE. Leaves ``model.cfg.cov_scale`` 1."""
    model.cfg = replace(model.cfg, cov_scale=1.0)
    pred = predict_scenes(model, scenes)
    p, c = metrics.most_probable(pred["pos"], pred["probs"], pred["cov"])
    regular = pred["regular"]
    m2 = mahalanobis_sq(pred["future"], p, c)[regular]
    scale = cov_scale_for(m2)
    in1, in2 = float((m2 <= scale).float().mean()), float((m2 <= 4.0 * scale).float().mean())
    fde = torch.linalg.vector_norm(p[:, -1] - pred["future"][:, -1], dim=-1)[regular]
    return {
        "cov_scale": scale,
        "in_1sigma": in1,
        "in_2sigma": in2,
        "deviation": max(abs(in1 - metrics.NOMINAL_1SIGMA), abs(in2 - metrics.NOMINAL_2SIGMA)),
        "fde": float(fde.mean()),
    }


def _training_batch(scenes: SceneSet, group, rng, cfg: TrainConfig):
    """The model inputs of one batch (lane offsets hidden at random) and its loss weights."""
    batch = scenes.subset_scenes(group)
    batch.raw = _hide_lane(batch.raw, rng, cfg.lane_dropout)
    weight = np.where(batch.event, cfg.event_weight, 1.0)
    weight = weight * np.asarray(cfg.family_weights)[batch.target_family()]
    return batch_tensors(batch), torch.from_numpy(weight).float()


def _snapshot(model: Predictor) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _forward(model: Predictor, bt: dict):
    return model(bt["raw"], bt["kind"], bt["nb"], bt["bandwidth"], bt["target"])


def _descend(model: Predictor, opt, loss: torch.Tensor) -> None:
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()


def calibrate(model, train_set, val_set, cfg: TrainConfig, rng, on_batch=None):
    """The calibration stage (see ``TrainConfig.calibration_batches``): returns the
    validation history (``calibration_shares`` every ``calibration_every`` batches,
    from batch 0) and the batch whose state the model keeps."""
    nominal = (metrics.NOMINAL_1SIGMA, metrics.NOMINAL_2SIGMA)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.calibration_lr)
    history = [{"batch": 0, **calibration_shares(model, val_set)}]
    best = (history[0]["deviation"], _snapshot(model), 0)
    step = 0
    while step < cfg.calibration_batches:
        order = rng.permutation(train_set.n_scenes)
        for group in iter_batches(train_set, cfg.batch_targets, order):
            model.train()
            bt, weight = _training_batch(train_set, group, rng, cfg)
            pos, cov, logits = _forward(model, bt)
            loss = mixture_nll(pos, cov, logits, bt["future"], weight)
            loss = loss + cfg.coverage_weight * coverage_loss(
                pos, cov, logits, bt["future"], nominal
            )
            _descend(model, opt, loss)
            step += 1
            if on_batch is not None:
                on_batch(step, cfg.calibration_batches, float(loss.detach()))
            if step % cfg.calibration_every == 0 or step == cfg.calibration_batches:
                history.append({"batch": step, **calibration_shares(model, val_set)})
                if history[-1]["deviation"] < best[0]:
                    best = (history[-1]["deviation"], _snapshot(model), step)
            if step >= cfg.calibration_batches:
                break
    model.load_state_dict(best[1])
    return history, best[2]


def fit_cov_scale(model: Predictor, scenes: SceneSet) -> float:
    """``cov_scale_for`` the most probable mode's predictions on ``scenes`` (the
    validation seeds), predicted without any scale."""
    return calibration_shares(model, scenes)["cov_scale"]


@dataclass
class TrainingData:
    """The training and validation scenes of a dataset folder, split by seed."""

    train_set: SceneSet
    val_set: SceneSet
    train_runs: list[dict]
    val_runs: list[dict]


def subset_validation(val_set: SceneSet, max_targets: int, rng) -> SceneSet:
    """A fixed, seeded subset of whole scenes with at most ``max_targets`` targets."""
    if val_set.n_targets <= max_targets:
        return val_set
    keep = rng.permutation(val_set.n_scenes)
    counts = np.bincount(val_set.target_scene, minlength=val_set.n_scenes)
    keep = np.sort(keep[: int(np.searchsorted(np.cumsum(counts[keep]), max_targets))])
    return val_set.subset_scenes(keep)


def load_training_data(data_dir, cfg: TrainConfig, rng, on_load=None) -> TrainingData:
    """The scenes of ``cfg.train_seeds`` and ``cfg.val_seeds`` (which must not overlap);
    no training seeds: every run but the validation ones."""
    train_seeds, val_seeds = parse_seeds(cfg.train_seeds), parse_seeds(cfg.val_seeds)
    # No seed list means every run, so an empty validation list would validate (choose
    # the epoch, calibrate) on the training runs themselves.
    if val_seeds is None:
        raise ValueError("no validation seeds: the best epoch and the calibration are chosen "
                         "on runs held out of training (e.g. --val-seeds 13-14)")  # fmt: skip
    if train_seeds and train_seeds & val_seeds:
        raise ValueError("train and validation seeds overlap")
    train_set, train_runs = load_scenes(data_dir, train_seeds, exclude_seeds=val_seeds,
                                        event_stride=1, progress=on_load)  # fmt: skip
    val_set, val_runs = load_scenes(data_dir, val_seeds, event_stride=None, progress=on_load)
    if train_set.n_targets == 0:
        raise ValueError(f"{data_dir}: no training samples for seeds {cfg.train_seeds or 'all'}")
    if val_set.n_targets == 0:  # found now, not after the first epoch
        raise ValueError(f"{data_dir}: no validation samples for seeds {cfg.val_seeds}")
    val_set = subset_validation(val_set, cfg.max_val_targets, rng)
    return TrainingData(train_set, val_set, train_runs, val_runs)


@dataclass
class Schedule:
    """Training progress in [0, 1]: batches done / planned, or time spent / the time
    allowed when a deadline is set and that share is larger."""

    total: int
    started: float
    deadline: float | None
    step: int = 0

    def progress(self) -> float:
        done = self.step / max(self.total, 1)
        if self.deadline is not None:
            spent = (time.perf_counter() - self.started) / max(self.deadline - self.started, 1.0)
            done = max(done, spent)
        return min(done, 1.0)

    def expired(self) -> bool:
        return self.deadline is not None and time.perf_counter() > self.deadline


def epoch_model_config(final: ModelConfig, cfg: TrainConfig, tight: bool) -> ModelConfig:
    """The model's own EKF floors in the tight epochs, ``cfg.loose_floors`` before them."""
    if tight:
        return final
    pos_std, vel_std, noise_std = cfg.loose_floors
    return replace(final, initial_pos_std=pos_std, initial_vel_std=vel_std, min_noise_std=noise_std)


def train_epoch(
    model: Predictor,
    opt,
    train_set: SceneSet,
    cfg: TrainConfig,
    rng,
    schedule: Schedule,
    on_batch=None,
):
    """One pass over ``train_set`` in a random order: winner-takes-all while the
    progress is below ``cfg.warmup``, the mixture NLL after it, with the cosine
    learning rate. Returns the batch losses, whether the last batch was in the
    warm-up and whether the deadline stopped the epoch."""
    model.train()
    losses = []
    wta = schedule.progress() < cfg.warmup
    order = rng.permutation(train_set.n_scenes)
    for group in iter_batches(train_set, cfg.batch_targets, order):
        bt, weight = _training_batch(train_set, group, rng, cfg)
        pos, cov, logits = _forward(model, bt)
        frac = schedule.progress()
        wta = frac < cfg.warmup
        if wta:
            loss = winner_takes_all(pos, cov, logits, bt["future"], weight)
        else:
            loss = mixture_nll(pos, cov, logits, bt["future"], weight)
        lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * frac))
        for g in opt.param_groups:
            g["lr"] = max(lr, cfg.lr * 0.02)
        _descend(model, opt, loss)
        losses.append(float(loss.detach()))
        schedule.step += 1
        if on_batch is not None:
            on_batch(schedule.step, schedule.total, losses[-1])
        if schedule.expired():
            return losses, wta, True
    return losses, wta, False


@dataclass
class EpochsResult:
    history: list[dict]
    best_epoch: int
    stopped_early: bool
    total_batches: int


def fit_epochs(
    model: Predictor,
    data: TrainingData,
    baseline_cov: torch.Tensor,
    cfg: TrainConfig,
    rng,
    deadline: float | None,
    on_batch=None,
    on_epoch=None,
) -> EpochsResult:
    """The epochs of training; leaves the model with its own EKF floors and the
    state of the best epoch: the best validation ANLL among the NLL-phase epochs
    with the final floors, else the last epoch."""
    train_set, val_set = data.train_set, data.val_set
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    batches_per_epoch = sum(1 for _ in iter_batches(train_set, cfg.batch_targets))
    schedule = Schedule(batches_per_epoch * cfg.epochs, time.perf_counter(), deadline)
    best = (math.inf, None, -1)
    history = []
    stopped_early = False
    final = model.cfg
    tight_from = 0 if cfg.loose_floors is None else max(cfg.epochs - cfg.tight_epochs, 0)
    for epoch in range(cfg.epochs):
        tight = epoch >= tight_from
        model.cfg = epoch_model_config(final, cfg, tight)
        t_epoch = time.perf_counter()
        losses, wta, stopped_early = train_epoch(
            model, opt, train_set, cfg, rng, schedule, on_batch
        )
        val = validate(model, val_set, baseline_cov)
        phase = "wta" if wta else "nll"
        report = EpochReport(
            epoch + 1, float(np.mean(losses)), val, time.perf_counter() - t_epoch, phase
        )
        history.append(asdict(report))
        if on_epoch is not None:
            on_epoch(report)
        # select on the mixture NLL once the NLL phase runs with the final floors
        score = val["anll"] if (phase == "nll" and tight) or epoch == cfg.epochs - 1 else math.inf
        # until a selectable epoch has run (a deadline may stop training before one),
        # the latest epoch is kept, as the docstring says
        if score < best[0] or best[0] == math.inf:
            best = (score, _snapshot(model), epoch + 1)
        if stopped_early:
            break
    model.cfg = final
    model.load_state_dict(best[1])
    return EpochsResult(history, best[2], stopped_early, schedule.total)


def training_card(
    model: Predictor,
    data_dir,
    data: TrainingData,
    cfg: TrainConfig,
    fit: EpochsResult,
    calibration: dict,
    wall_s: float,
    load_s: float,
) -> dict:
    """The model card the checkpoint carries: configuration, data, history, calibration."""
    return {
        "model": "MTP-GO-style graph GRU encoder, attention decoder, double-integrator EKF",
        "config": model.cfg.to_dict(),  # the checkpoint's: cov_scale as calibrated
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "training": {
            **{k: v for k, v in asdict(cfg).items() if k != "model"},
            "epochs_run": len(fit.history),
            "best_epoch": fit.best_epoch,
            "stopped_early": fit.stopped_early,
            "wall_time_s": round(wall_s, 1),
            "data_load_s": round(load_s, 1),
            "torch": torch.__version__,
        },
        "data": {
            "root": Path(data_dir).name,  # the folder's name: no machine path in the card
            "train_runs": [r["run_id"] for r in data.train_runs],
            "val_runs": [r["run_id"] for r in data.val_runs],
            "train": describe(data.train_set),
            "validation": describe(data.val_set),
        },
        "history": fit.history,
        "calibration": calibration,
        "nominal_calibration": [metrics.NOMINAL_1SIGMA, metrics.NOMINAL_2SIGMA],
    }


def train(
    data_dir,
    out_path,
    cfg: TrainConfig | None = None,
    on_batch: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[EpochReport], None] | None = None,
    on_load: Callable[[int, int, str], None] | None = None,
) -> dict:
    """Train, keep the best epoch by validation ANLL, write the checkpoint; returns the card."""
    cfg = cfg or TrainConfig()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t_start = time.perf_counter()
    data = load_training_data(data_dir, cfg, rng, on_load)
    load_s = time.perf_counter() - t_start
    baseline_cov = fit_baseline_covariance(data.train_set)

    model = Predictor(cfg.model)
    deadline = None if cfg.max_minutes is None else t_start + 60.0 * cfg.max_minutes
    fit = fit_epochs(model, data, baseline_cov, cfg, rng, deadline, on_batch, on_epoch)
    stage, kept = [], 0
    if cfg.calibration_batches > 0 and not fit.stopped_early:

        def on_stage_batch(k, n, loss):
            if on_batch is not None:
                on_batch(fit.total_batches + k, fit.total_batches + n, loss)

        stage, kept = calibrate(model, data.train_set, data.val_set, cfg, rng, on_stage_batch)
    model.cfg = replace(model.cfg, cov_scale=fit_cov_scale(model, data.val_set))
    calibration = {
        "cov_scale": model.cfg.cov_scale,
        "val_after": validate(model, data.val_set, baseline_cov),
        "stage": stage,  # validation shares along the calibration stage
        "stage_batch_kept": kept,
    }
    wall = time.perf_counter() - t_start
    card = training_card(model, data_dir, data, cfg, fit, calibration, wall, load_s)
    checkpoint.save(out_path, model, baseline_cov, card)
    return card
