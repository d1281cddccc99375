"""What a forecast is, and the kinematic forecasts that need no network (no torch).

A :class:`Forecast` holds, for every agent of the frame it was made at, L modes
over the horizon: probabilities, mean positions and covariances in the world
frame. ``TrajectoryPredictor.predict`` (``risknet.predict.api``) makes the
learned one; :func:`kinematic_forecast` makes the constant-velocity (``cv``) or
constant-acceleration (``ca``) one, a single mode from the agent's current
state, with the error covariances that ``risknet evaluate`` fits for these
baselines on the training split (shipped beside the checkpoint as JSON, so that
this module needs neither torch nor the checkpoint itself).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from risknet.frame import Frame
from risknet.predict.dataset import DT, FAMILY_NAMES, HORIZON

KINEMATIC_MODELS = ("cv", "ca")
#: beside the checkpoint: ``[families + 1, 2 (cv, ca), H, 2, 2]`` m^2, target frame
#: (x along the agent's heading, y to its left); the last row pools all families
BASELINE_COV_NAME = "predictor.baseline-cov.json"


@dataclass(frozen=True)
class Forecast:
    """Predicted modes of every agent of the frame it was made at (world frame)."""

    agent_id: np.ndarray  # [N]
    time: float  # [s] prediction time t
    horizon_s: np.ndarray  # [H] seconds after t
    positions: np.ndarray  # [N, L, H, 2] m
    covariances: np.ndarray  # [N, L, H, 2, 2] m^2
    probabilities: np.ndarray  # [N, L]
    # [N] how many of the 0.2 s history steps (t included) each agent was seen on, as
    # the predictor was given them; None for the kinematic forecasts (no history)
    history_steps: np.ndarray | None = None


def shipped_baseline_cov_path() -> Path:
    return Path(str(resources.files("risknet.predict") / "checkpoints" / BASELINE_COV_NAME))


def save_baseline_covariances(path: str | Path, covariances: np.ndarray) -> None:
    """Write the fitted baseline covariances as JSON (``tools/train_checkpoint.py``)."""
    cov = np.asarray(covariances, dtype=np.float64)
    payload = {
        "families": [*FAMILY_NAMES, "(pooled)"],
        "models": list(KINEMATIC_MODELS),
        "dt_s": DT,
        "shape": list(cov.shape),
        "covariances": cov.round(6).tolist(),
    }
    Path(path).write_text(json.dumps(payload))


def load_baseline_covariances(path: str | Path | None = None) -> np.ndarray:
    """``[families + 1, 2, H, 2, 2]`` from the JSON file (default: the shipped one)."""
    path = shipped_baseline_cov_path() if path is None else Path(path)
    try:
        payload = json.loads(path.read_text())
        cov = np.asarray(payload["covariances"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a baseline covariance file ({exc})") from None
    if cov.shape != (len(FAMILY_NAMES) + 1, len(KINEMATIC_MODELS), HORIZON, 2, 2):
        raise ValueError(f"{path}: covariances of shape {cov.shape}, expected "
                         f"{(len(FAMILY_NAMES) + 1, 2, HORIZON, 2, 2)}")  # fmt: skip
    return cov


def _rotated(local: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """``R(heading) @ local @ R(heading)^T`` for every agent and horizon step:
    ``[H, 2, 2]`` covariances in the heading frame -> ``[N, H, 2, 2]`` in the world
    frame, written out element by element (a stack of 2x2 matrix products through
    ``@`` costs about a millisecond for 380 agents x 25 steps, this a tenth)."""
    c = np.cos(heading)[:, None]  # [N, 1]
    s = np.sin(heading)[:, None]
    l00, l01, l10, l11 = local[:, 0, 0], local[:, 0, 1], local[:, 1, 0], local[:, 1, 1]  # [H]
    # R @ L, row by row, then times R^T = [[c, s], [-s, c]]
    a00, a01 = c * l00 - s * l10, c * l01 - s * l11  # [N, H]
    a10, a11 = s * l00 + c * l10, s * l01 + c * l11
    out = np.empty((heading.shape[0], local.shape[0], 2, 2))
    out[..., 0, 0] = a00 * c - a01 * s
    out[..., 0, 1] = a00 * s + a01 * c
    out[..., 1, 0] = a10 * c - a11 * s
    out[..., 1, 1] = a10 * s + a11 * c
    return out


def kinematic_forecast(
    frame: Frame,
    model: str = "cv",
    family: str | None = None,
    covariances: np.ndarray | None = None,
) -> Forecast:
    """One mode per agent of ``frame``: constant velocity (``x + v t``) or constant
    acceleration (``+ a t^2 / 2``, ``a`` along the heading, stopping at standstill;
    ``risknet.probabilistic.kinematic_means``), t = 0.2 s ... 5 s, with
    the fitted error covariances of that baseline for ``family`` (pooled if unknown),
    rotated from the agent's heading frame into the world frame."""
    if model not in KINEMATIC_MODELS:
        raise ValueError(f"forecast model {model!r}; allowed: {', '.join(KINEMATIC_MODELS)}")
    cov = load_baseline_covariances() if covariances is None else covariances
    row = FAMILY_NAMES.index(family) if family in FAMILY_NAMES else len(FAMILY_NAMES)
    local = cov[row, KINEMATIC_MODELS.index(model)]  # [H, 2, 2]
    from risknet.probabilistic import kinematic_means

    t = DT * np.arange(1, HORIZON + 1)  # [H]
    pos = kinematic_means(frame, HORIZON, DT, accel=model == "ca")
    world = _rotated(local, frame.heading)  # [N, H, 2, 2]
    return Forecast(
        agent_id=frame.agent_id,
        time=float(frame.time),
        horizon_s=t,
        positions=pos[:, None],
        covariances=world[:, None],
        probabilities=np.ones((frame.n, 1)),
    )
