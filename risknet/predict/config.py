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
    # The shipped sizes are set by cost as much as by accuracy: a run forecasts every
    # agent every 0.2 s, and the forward pass is bound by element-wise work on
    # [agents x neighbours x attention] and [agents x modes x decoder] tensors, not by
    # the GRU widths. Three modes, a 16-wide attention and a control held for 1 s
    # (5 decoder steps instead of 13) cost about 0.6 of six modes, 32 and 0.4 s with
    # the forecast risk included, at the held-out accuracy in docs/predictor.md.
    hidden: int = 64  # encoder GRU state
    decoder_hidden: int = 32
    attention: int = 16  # attention key size (graph and temporal)
    modes: int = 3  # L
    horizon: int = HORIZON
    max_accel: float = 10.0  # [m/s^2] bound of the control input
    control_every: int = 5  # decoder steps emit a control held over this many 0.2 s steps
    # Lambda_0, the uncertainty of the observed state at t (EKF initial covariance).
    # It is a floor under every predicted covariance, so it must stay below the errors
    # of the most predictable agents: a velocity std of 0.02 m/s alone spreads 0.1 m
    # at 5 s, wider than the errors of most SUMO cars, and the 1-sigma ellipse then
    # holds far more than its nominal 39 % (see docs/predictor.md).
    initial_pos_std: float = 0.005  # [m] SUMO's positions are exact
    initial_vel_std: float = 0.002  # [m/s]
    # floor of the process noise's Cholesky diagonal [m/s^2]: SUMO's car following
    # is smooth enough that many 5 s futures are known to a few cm; a floor of 0.01
    # holds those covariances wider than the NLL wants (it improves when they are
    # shrunk post hoc), 0.001 lets the core of the error distribution tighten
    min_noise_std: float = 1e-3
    # calibration: every output covariance is multiplied by this; fitted on the
    # validation seeds after training so that the most probable mode's 1- and
    # 2-sigma ellipses hold their nominal shares (train.fit_cov_scale)
    cov_scale: float = 1.0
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
    # event windows (the actor of a fired event, trigger to end) are rare: 0.5 % of
    # the regular samples. Training takes every 0.2 s time step inside them (not only
    # the 1 s grid) and weighs each of those targets this many times in the loss.
    # Of 2x, 5x and 10x, 5x keeps the overall validation FDE gain over CV and raises
    # that of the event windows; 10x trades the overall gain away (see docs/predictor.md)
    event_weight: float = 5.0
    # per family (highway, intersection, roundabout): the roundabout has few of the
    # training targets but over a third of the total error; of the weights 1x, 3x and
    # 5x for its targets, 5x gives the lowest validation FDE (see docs/predictor.md)
    family_weights: tuple[float, float, float] = (1.0, 1.0, 5.0)
    # The model's EKF floors (initial position/velocity std, process-noise floor) are
    # tight, which lets the NLL shrink the covariances of predictable agents to a
    # few cm; trained that way from the start, the mean trajectories lag (the NLL of
    # near-exact samples dominates the gradient). So the first epochs run with these
    # loose floors (position 0.01 m, velocity 0.02 m/s, process noise 0.01 m/s^2),
    # the last ``tight_epochs`` and inference with the model's own; the best epoch
    # is chosen among those.
    loose_floors: tuple[float, float, float] | None = (0.01, 0.02, 0.01)
    tight_epochs: int = 2
    # Calibration stage, after the epochs. The mixture NLL leaves the most probable
    # mode's ellipses the wrong shape for its own coverage: too many true positions
    # inside 1 sigma and too few inside 2 sigma, and no post-hoc scale (one, per
    # horizon step, by mode probability, family or speed) brings both within 10
    # points of nominal (39 / 86 %): the tail beyond 4 sigma is too heavy. So the
    # best epoch is trained on for ``calibration_batches`` more batches at
    # ``calibration_lr`` with ``coverage_weight`` times the squared distance of the
    # soft 1- and 2-sigma shares from nominal added to the NLL (losses.coverage_loss:
    # covariances only, the trajectories get no gradient from it), and every
    # ``calibration_every`` batches the state whose validation shares (after the
    # covariance scale) are closest to nominal is kept, the stage's starting state
    # included. 0 batches turns it off.
    # The shares improve early in the stage and the NLL pulls them back later on,
    # hence the frequent validation and the kept best state; the same term in the
    # last epochs instead, where the NLL pulls hardest, does no better (see
    # docs/predictor.md for the figures).
    calibration_batches: int = 1000
    calibration_lr: float = 2e-4
    calibration_every: int = 125
    coverage_weight: float = 1000.0
    train_seeds: str = "1-12"
    val_seeds: str = "13-14"
    model: ModelConfig = field(default_factory=ModelConfig)
