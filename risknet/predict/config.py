"""The predictor's configuration dataclasses, free of torch.

They live apart from the model and the training loop so that building the
``risknet`` command line (which shows their defaults in ``--help``) does not
import torch: every other command starts without paying for it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from risknet.predict.dataset import DT, HORIZON


@dataclass(frozen=True)
class ModelConfig:
    hidden: int = 64  # encoder GRU state
    decoder_hidden: int = 32
    attention: int = 32  # attention key size (graph and temporal)
    modes: int = 6  # L
    horizon: int = HORIZON
    max_accel: float = 10.0  # [m/s^2] bound of the control input
    control_every: int = 2  # decoder steps emit a control held over this many 0.2 s steps
    # Lambda_0, the uncertainty of the observed state at t (EKF initial covariance)
    initial_pos_std: float = 0.01  # [m] SUMO positions are exact to ~1 cm
    initial_vel_std: float = 0.02  # [m/s]
    dt: float = DT

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainConfig:
    epochs: int = 6
    warmup: float = 0.15  # share of training (by progress) with winner-takes-all first
    batch_targets: int = 192
    lr: float = 2e-3
    weight_decay: float = 0.0
    seed: int = 0
    threads: int = 1
    max_minutes: float | None = None  # stop early (after the running batch) past this
    lane_dropout: float = 0.25
    max_val_targets: int = 6000
    train_seeds: str = "1-12"
    val_seeds: str = "13-14"
    model: ModelConfig = field(default_factory=ModelConfig)
