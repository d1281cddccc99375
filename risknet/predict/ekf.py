"""The motion model and the EKF time update of the decoder (paper eq. 22-23).

Motion model: a second-order (double-integrator) model in the target's frame,
state ``[x, y, vx, vy]``, control ``u = [ax, ay]`` [m/s^2], held constant over
each 0.2 s step (zero-order hold, integrated exactly):

    x_{p+1} = x_p + v_p dt + u_p dt^2 / 2,    v_{p+1} = v_p + u_p dt        (22)
    Lambda_{p+1} = F Lambda_p F^T + G Q_p G^T                               (23)

with ``F = df/dx = [[I, dt I], [0, I]]`` and ``G = [[dt^2/2 I], [dt I]]``; ``Q_p``
is the 2x2 covariance of the control (acceleration) noise that the decoder
predicts per step and mode, as a Cholesky factor so it is SPD by construction.

Why this model rather than the kinematic single-track: the same model serves
cars, trucks, bicycles and pedestrians (a single-track model needs a wheelbase
per kind and is singular at standstill, where pedestrians turn on the spot);
the network's outputs are accelerations, bounded and easy to keep physical; and
the model is linear, so the EKF's Jacobian is exact and the propagated
covariance has no linearisation error. Starting from a diagonal Lambda_0 the
position covariance then grows monotonically over the horizon (the cross term
stays positive), which tests check.
"""

from __future__ import annotations

import torch

DT = 0.2


def transition(
    dt: float = DT, dtype=torch.float32, device=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``F [4, 4]`` and ``G [4, 2]`` of the double integrator over one step."""
    eye = torch.eye(2, dtype=dtype, device=device)
    zero = torch.zeros(2, 2, dtype=dtype, device=device)
    f = torch.cat([torch.cat([eye, dt * eye], 1), torch.cat([zero, eye], 1)], 0)
    g = torch.cat([0.5 * dt * dt * eye, dt * eye], 0)
    return f, g


def step_state(pos: torch.Tensor, vel: torch.Tensor, u: torch.Tensor, dt: float = DT):
    """Eq. (22): exact integration of constant acceleration over one step."""
    return pos + vel * dt + 0.5 * u * dt * dt, vel + u * dt


def cholesky_2x2(raw: torch.Tensor, min_std: float = 1e-2) -> torch.Tensor:
    """``[..., 3]`` network outputs -> lower-triangular ``[..., 2, 2]`` with a positive diagonal."""
    l11 = torch.nn.functional.softplus(raw[..., 0]) + min_std
    l21 = raw[..., 1]
    l22 = torch.nn.functional.softplus(raw[..., 2]) + min_std
    zero = torch.zeros_like(l11)
    return torch.stack([torch.stack([l11, zero], -1), torch.stack([l21, l22], -1)], -2)


def step_covariance(
    cov: torch.Tensor, q_chol: torch.Tensor, f: torch.Tensor, g: torch.Tensor
) -> torch.Tensor:
    """Eq. (23): ``cov [..., 4, 4]``, ``q_chol [..., 2, 2]`` -> the next ``[..., 4, 4]``."""
    gl = g @ q_chol  # [..., 4, 2]
    new = f @ cov @ f.transpose(-1, -2) + gl @ gl.transpose(-1, -2)
    return 0.5 * (new + new.transpose(-1, -2))  # keep it exactly symmetric


def initial_covariance(
    batch_shape, pos_std: float = 0.01, vel_std: float = 0.02, dtype=torch.float32
) -> torch.Tensor:
    """Lambda_0: the uncertainty of the observed state at t (SUMO positions are exact to 1 cm)."""
    diag = torch.tensor([pos_std**2, pos_std**2, vel_std**2, vel_std**2], dtype=dtype)
    return torch.diag(diag).expand(*batch_shape, 4, 4).clone()


def q_from_cholesky(raw: torch.Tensor, min_std: float = 1e-2):
    """``[..., 3]`` network outputs -> the entries (q11, q12, q22) of Q = L L^T."""
    l11 = torch.nn.functional.softplus(raw[..., 0]) + min_std
    l21 = raw[..., 1]
    l22 = torch.nn.functional.softplus(raw[..., 2]) + min_std
    return l11 * l11, l11 * l21, l21 * l21 + l22 * l22


def position_noise_weights(horizon: int, dt: float = DT) -> torch.Tensor:
    """``W [H, H]``: the position block of eq. (23) unrolled, ``P_p = P_p^0 + sum_k W[p, k] Q_k``.

    For the double integrator ``F^m G`` has position part ``dt^2 (m + 1/2) I``, so the
    noise of step k (1-based) reaches the position covariance of step p >= k with
    weight ``(dt^2 (p - k + 1/2))^2``. Unrolling the recursion this way gives the same
    matrices as ``step_covariance`` step by step (a test checks it) in one matmul.
    """
    p = torch.arange(1, horizon + 1)[:, None]
    k = torch.arange(1, horizon + 1)[None, :]
    w = (dt * dt * (p - k + 0.5)) ** 2
    return torch.where(k <= p, w, torch.zeros_like(w)).float()


def position_covariance_closed_form(q11, q12, q22, pos_std=0.01, vel_std=0.02, dt: float = DT):
    """Eq. (23)'s position block for all steps: ``q.. [N, H]`` -> ``[N, H, 2, 2]``.

    Starts from ``initial_covariance(pos_std, vel_std)``: its position block grows as
    ``pos_std^2 + (p dt vel_std)^2`` per axis.
    """
    horizon = q11.shape[-1]
    w = position_noise_weights(horizon, dt).to(q11.dtype)
    base = pos_std**2 + (torch.arange(1, horizon + 1, dtype=q11.dtype) * dt * vel_std) ** 2
    p11 = q11 @ w.T + base
    p12 = q12 @ w.T
    p22 = q22 @ w.T + base
    return torch.stack([torch.stack([p11, p12], -1), torch.stack([p12, p22], -1)], -2)
