"""Multi-modal trajectory prediction (paper section 4.2.2, eq. 12-25): an MTP-GO-style
graph GRU encoder, an attention decoder driving a double-integrator motion model,
an EKF time update for the covariances, L modes with probabilities.

- ``dataset``: samples from an ``agents`` Parquet dataset (5 Hz, local graphs, masks);
- ``model``: the network; ``ekf``: motion model and covariance propagation;
- ``losses``, ``metrics``: mixture NLL (eq. 25), MTP-GO's metrics;
- ``train``, ``evaluate``: training split by seed, held-out tables vs CV/CA;
- ``api``: ``TrajectoryPredictor.load().predict(frames)``; ``checkpoint``: files;
- ``forecast``: the Forecast type and the torch-free cv / ca forecasts.

Imports torch and pyarrow, never SUMO, Zenoh or ``bridge``.
"""

__all__ = ["CheckpointError", "Forecast", "TrajectoryPredictor"]


def __getattr__(name: str):
    # Lazy: importing a torch-free submodule (config, dataset) must not import torch.
    if name == "Forecast":
        from risknet.predict.forecast import Forecast

        return Forecast
    if name == "TrajectoryPredictor":
        from risknet.predict import api

        return api.TrajectoryPredictor
    if name == "CheckpointError":
        from risknet.predict.checkpoint import CheckpointError

        return CheckpointError
    raise AttributeError(f"module 'risknet.predict' has no attribute {name!r}")
