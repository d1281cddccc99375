"""Saving and loading predictor checkpoints (``torch.load(..., weights_only=True)``).

A checkpoint is a plain dict of tensors and JSON-able values:
``format``, ``version``, ``config`` (ModelConfig), ``state_dict``,
``baseline_cov`` (the constant-velocity / constant-acceleration Gaussians fitted
on the training split: ``[families + 1, 2, H, 2, 2]``, target frame), ``card``.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path

import torch

from risknet.predict.dataset import DT, FAMILY_NAMES, HORIZON
from risknet.predict.model import ModelConfig, Predictor

FORMAT = "risknet-predictor"
VERSION = 1
SHIPPED_NAME = "predictor.pt"


class CheckpointError(ValueError):
    """A file that is not a readable risknet predictor checkpoint (one line)."""


def shipped_path() -> Path:
    return Path(str(resources.files("risknet.predict") / "checkpoints" / SHIPPED_NAME))


def save(path: str | Path, model: Predictor, baseline_cov: torch.Tensor, card: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "config": model.cfg.to_dict(),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "baseline_cov": baseline_cov.detach().clone().float(),
        "card": json.dumps(card),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(blob, tmp)
    tmp.replace(path)


def load(path: str | Path | None = None) -> tuple[Predictor, torch.Tensor, dict]:
    """``(model in eval mode, baseline_cov, card)``; CheckpointError names what is wrong."""
    path = shipped_path() if path is None else Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for damaged or foreign files
        raise CheckpointError(
            f"{path}: not a readable predictor checkpoint (damaged, or not a torch file: "
            f"{type(exc).__name__})"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a risknet predictor checkpoint (no '{FORMAT}' header)")
    if blob.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {blob.get('version')}, this risknet reads {VERSION}"
        )
    try:
        cfg = ModelConfig(**blob["config"])
        model = Predictor(cfg)
        model.load_state_dict(blob["state_dict"])
        card = json.loads(blob.get("card") or "{}")
        baseline_cov = blob["baseline_cov"]
    except Exception as exc:
        raise CheckpointError(
            f"{path}: damaged predictor checkpoint ({type(exc).__name__})"
        ) from None
    problem = _mismatch(cfg, baseline_cov, card)
    if problem:
        raise CheckpointError(f"{path}: {problem}")
    model.eval()
    return model, baseline_cov, card


def _mismatch(cfg: ModelConfig, baseline_cov, card) -> str | None:
    """What makes a checkpoint that loaded unusable here, or None. The data, the run's
    forecast and the evaluation all work on DT steps over HORIZON; a checkpoint made
    for other ones would fail at the first forecast step, or label its times wrongly."""
    if cfg.horizon != HORIZON or not math.isclose(cfg.dt, DT):
        return (
            f"made for {cfg.horizon} steps of {cfg.dt:g} s, this risknet forecasts "
            f"{HORIZON} steps of {DT:g} s"
        )
    if not (math.isfinite(cfg.cov_scale) and cfg.cov_scale > 0):
        return f"cov_scale {cfg.cov_scale!r} is not a positive number"
    shape = (len(FAMILY_NAMES) + 1, 2, HORIZON, 2, 2)
    if (
        not isinstance(baseline_cov, torch.Tensor)
        or tuple(baseline_cov.shape) != shape
        or not baseline_cov.is_floating_point()
        or not bool(torch.isfinite(baseline_cov).all())
    ):
        got = tuple(baseline_cov.shape) if isinstance(baseline_cov, torch.Tensor) else "none"
        return f"baseline covariances of shape {got}, expected finite ones of shape {shape}"
    if not isinstance(card, dict) or not isinstance(card.get("training", {}), dict):
        return "its card is not a JSON object with a 'training' object"
    return None
