"""Training losses: the mixture NLL of eq. (25) and its winner-takes-all warm-up."""

from __future__ import annotations

import math

import torch


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """log N(x | mean, cov) of 2-D points: x, mean ``[..., 2]``, cov ``[..., 2, 2]``."""
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = (a * d - b * b).clamp(min=1e-12)
    dx, dy = (x - mean).unbind(-1)
    maha = (d * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
    return -0.5 * maha - 0.5 * torch.log(det) - math.log(2 * math.pi)


def mahalanobis_sq(x: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = (a * d - b * b).clamp(min=1e-12)
    dx, dy = (x - mean).unbind(-1)
    return (d * dx * dx - 2 * b * dx * dy + a * dy * dy) / det


def mixture_nll_per_step(pos, cov, logits, future) -> torch.Tensor:
    """``[B, H]``: -log sum_l pi_l N(x_p | mu_pl, Lambda_pl), eq. (25) before the sum over p.

    pos ``[B, L, H, 2]``, cov ``[B, L, H, 2, 2]``, logits ``[B, L]``, future ``[B, H, 2]``.
    """
    logp = gaussian_log_prob(future[:, None], pos, cov)  # [B, L, H]
    log_pi = torch.log_softmax(logits, -1)[..., None]
    return -torch.logsumexp(log_pi + logp, dim=1)


def _mean(per_target: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    if weight is None:
        return per_target.mean()
    return (per_target * weight).sum() / weight.sum()


def mixture_nll(pos, cov, logits, future, weight=None) -> torch.Tensor:
    """Eq. (25): summed over the horizon, averaged over targets (``weight [B]`` per target)."""
    return _mean(mixture_nll_per_step(pos, cov, logits, future).sum(-1), weight)


def winner_takes_all(pos, cov, logits, future, weight=None) -> torch.Tensor:
    """Warm-up loss: the Gaussian NLL of the mode closest to the truth (by ADE) plus the
    cross-entropy that makes that mode the most probable one. Only the winner gets the
    regression gradient, so the modes spread out instead of collapsing onto the mean."""
    err = torch.linalg.vector_norm(pos - future[:, None], dim=-1).mean(-1)  # [B, L]
    best = err.argmin(-1)
    idx = best[:, None, None, None]
    p = pos.gather(1, idx.expand(-1, 1, *pos.shape[2:])).squeeze(1)
    c = cov.gather(1, idx[..., None].expand(-1, 1, *cov.shape[2:])).squeeze(1)
    nll = -gaussian_log_prob(future, p, c).sum(-1)
    ce = torch.nn.functional.cross_entropy(logits, best, reduction="none")
    return _mean(nll + ce, weight)


def soft_coverage(m2: torch.Tensor, radius_sq: float, temperature: float = 0.2) -> torch.Tensor:
    """A differentiable share of squared Mahalanobis distances ``m2`` within
    ``radius_sq``: a sigmoid step in log distance (``temperature`` wide), so points
    near the ellipse's edge get a gradient and points far inside or outside none."""
    log_m2 = torch.log(m2.clamp(min=1e-8))
    return torch.sigmoid((math.log(radius_sq) - log_m2) / temperature).mean()


def coverage_loss(pos, cov, logits, future, targets: tuple[float, float]) -> torch.Tensor:
    """Squared distance of the most probable mode's 1- and 2-sigma coverage (soft, over
    the batch's true positions) from ``targets``. Only the covariances get its
    gradient: the mean is detached, so the term cannot buy coverage by moving the
    predicted trajectories (tried: FDE +7 %)."""
    best = logits.detach().argmax(-1)
    rows = torch.arange(pos.shape[0])
    m2 = mahalanobis_sq(future, pos[rows, best].detach(), cov[rows, best])
    in1, in2 = soft_coverage(m2, 1.0), soft_coverage(m2, 4.0)
    return (in1 - targets[0]) ** 2 + (in2 - targets[1]) ** 2
