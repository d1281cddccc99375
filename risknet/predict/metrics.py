"""Prediction metrics, as MTP-GO defines them (positions only; docs/references.md).

All functions take predictions for B targets with L modes over H steps:
``pos [B, L, H, 2]``, ``cov [B, L, H, 2, 2]`` (may be None), ``probs [B, L]``,
and the truth ``future [B, H, 2]``, in any common frame (the metrics are
invariant to rotation and translation). Each returns per-target values
``[B]``, so the caller can average over any subset (a family, event windows).

- ADE / FDE: mean / final displacement of the MOST PROBABLE mode (not best-of-L);
- APDE: mean over the most probable mode's points of the distance to the nearest
  point of the true future path (the 25 true positions);
- NLL of the Gaussian mixture per target and step; ANLL = its mean over the
  horizon (the sum over time / T), FNLL = its value at the last step;
- miss: FDE > 2 m; minADE / minFDE: the best mode by ADE / by FDE;
- calibration: the share of true positions inside the 1-sigma / 2-sigma ellipse
  of the most probable mode (Mahalanobis distance^2 <= 1 / <= 4; nominal
  39.3 % / 86.5 % for a 2-D Gaussian).
"""

from __future__ import annotations

import math

import torch

from risknet.predict.losses import mahalanobis_sq, mixture_nll_per_step

MISS_THRESHOLD_M = 2.0
NOMINAL_1SIGMA = 1.0 - math.exp(-0.5)  # 0.393
NOMINAL_2SIGMA = 1.0 - math.exp(-2.0)  # 0.865


def most_probable(pos: torch.Tensor, probs: torch.Tensor, cov: torch.Tensor | None = None):
    best = probs.argmax(-1)
    p = pos[torch.arange(pos.shape[0]), best]
    c = None if cov is None else cov[torch.arange(pos.shape[0]), best]
    return p, c


def displacement(pos_ml: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """``[B, H]`` distance of each predicted point to the true one."""
    return torch.linalg.vector_norm(pos_ml - future, dim=-1)


def ade(pos, probs, future) -> torch.Tensor:
    p, _ = most_probable(pos, probs)
    return displacement(p, future).mean(-1)


def fde(pos, probs, future) -> torch.Tensor:
    p, _ = most_probable(pos, probs)
    return displacement(p, future)[:, -1]


def apde(pos, probs, future) -> torch.Tensor:
    p, _ = most_probable(pos, probs)
    d = torch.cdist(p, future)  # [B, H, H]
    return d.min(-1).values.mean(-1)


def min_ade(pos, future) -> torch.Tensor:
    return torch.linalg.vector_norm(pos - future[:, None], dim=-1).mean(-1).min(-1).values


def min_fde(pos, future) -> torch.Tensor:
    return torch.linalg.vector_norm(pos[:, :, -1] - future[:, None, -1], dim=-1).min(-1).values


def nll_per_step(pos, cov, probs, future) -> torch.Tensor:
    logits = torch.log(probs.clamp(min=1e-12))
    return mixture_nll_per_step(pos, cov, logits, future)


def calibration(pos, cov, probs, future) -> tuple[torch.Tensor, torch.Tensor]:
    """Per target: the share of its H true positions inside the 1- and 2-sigma ellipses."""
    p, c = most_probable(pos, probs, cov)
    m2 = mahalanobis_sq(future, p, c)
    return (m2 <= 1.0).float().mean(-1), (m2 <= 4.0).float().mean(-1)


def per_target_metrics(pos, cov, probs, future) -> dict[str, torch.Tensor]:
    """Every metric per target ``[B]`` (mean them for the table)."""
    out = {
        "ade": ade(pos, probs, future),
        "fde": fde(pos, probs, future),
        "apde": apde(pos, probs, future),
        "min_ade": min_ade(pos, future),
        "min_fde": min_fde(pos, future),
    }
    out["miss_rate"] = (out["fde"] > MISS_THRESHOLD_M).float()
    if cov is not None:
        nll = nll_per_step(pos, cov, probs, future)
        out["anll"] = nll.mean(-1)
        out["fnll"] = nll[:, -1]
        c1, c2 = calibration(pos, cov, probs, future)
        out["in_1sigma"] = c1
        out["in_2sigma"] = c2
    return out


def summarise(per_target: dict[str, torch.Tensor], mask: torch.Tensor | None = None) -> dict:
    """Means over the targets where ``mask`` holds, plus the count."""
    first = next(iter(per_target.values()))
    m = torch.ones_like(first, dtype=torch.bool) if mask is None else mask
    n = int(m.sum())
    out: dict[str, float | int] = {"n": n}
    for k, v in per_target.items():
        out[k] = float(v[m].mean()) if n else float("nan")
    return out
