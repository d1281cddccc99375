"""Risk forecasting in the run: every 0.2 s of simulated time, forecast every agent and
score each pair's expected field over the next seconds (paper eq. 26-30).

The run adds a :class:`ForecastHook` when ``RunSpec.forecast`` names a model:

- ``learned``: the shipped trajectory predictor (``risknet.predict``), all agents
  of the step in one batch, from the recent frames on the predictor's 0.2 s grid;
  an agent seen on fewer than ``MIN_HISTORY_STEPS`` grid steps is not forecast;
- ``cv`` / ``ca``: constant velocity / acceleration with the fitted error
  covariances (``risknet.predict.forecast``), no torch.

On a forecast step the hook adds ``risk_forecast`` (R_ij, eq. 29) to the step's
scores, so the pairs table, the agents table (R_i, eq. 30), alerts and the live
topics carry it like any measure; between forecast steps it is null. With
``store_forecasts`` it also writes the ``forecasts`` table, one row per forecast
time x agent x mode x horizon step. It does not act on SUMO, so the run scores
and forecasts on its second thread while SUMO steps (``lockstep = False``).
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from bridge.sim.spec import FORECAST_MODELS, ForecastError
from bridge.store.tables import FORECASTS_SCHEMA, forecast_rows
from risknet.measures import FORECAST_COLUMNS
from risknet.predict.dataset import DT, MAX_HISTORY

#: grid steps (0.2 s apart) an agent must have been seen on to get a learned forecast:
#: with one, the predictor has no velocity change to go on and the mode is a guess
MIN_HISTORY_STEPS = 2


def on_grid(time_s: float) -> bool:
    """Whether ``time_s`` is a forecast time (a multiple of the predictor's 0.2 s)."""
    k = time_s / DT
    return abs(k - round(k)) < 1e-6


def load_predictor(checkpoint: str | None = None):
    """The ``TrajectoryPredictor`` of ``checkpoint`` (None: the shipped one);
    ForecastError when it does not load."""
    from risknet.predict.api import TrajectoryPredictor
    from risknet.predict.checkpoint import CheckpointError

    try:
        return TrajectoryPredictor.load(checkpoint)
    except CheckpointError as exc:
        raise ForecastError(f"--forecast-checkpoint: {exc}") from None


class Forecaster:
    """Makes the forecast of one step from the run's recent frames (no run state)."""

    def __init__(
        self, model: str, family: str | None, checkpoint: str | None = None, predictor=None
    ) -> None:
        """``predictor``: a loaded ``TrajectoryPredictor`` to use instead of loading
        ``checkpoint`` (see :func:`load_predictor`), so that runs can share one."""
        if model not in FORECAST_MODELS:
            raise ValueError(f"forecast model {model!r}; allowed: {', '.join(FORECAST_MODELS)}")
        self.model, self.family = model, family
        self.predictor = None
        if model == "learned":
            self.predictor = predictor if predictor is not None else load_predictor(checkpoint)
            import torch

            # One intra-op thread: the forecast runs beside SUMO's step, which has
            # the other core; more threads would only contend with it.
            torch.set_num_threads(1)
        else:
            from risknet.predict.forecast import load_baseline_covariances

            self.covariances = load_baseline_covariances()

    def __call__(self, frames):
        """The ``ModeForecast`` of the last of ``frames`` (oldest first, 0.2 s grid)."""
        from risknet.predict.forecast import kinematic_forecast
        from risknet.probabilistic import ModeForecast

        frame = frames[-1]
        if self.predictor is None:
            made = kinematic_forecast(frame, self.model, self.family, self.covariances)
            return ModeForecast.from_prediction(frame, made)
        made = self.predictor.predict(frames, family=self.family)
        # the predictor's own count of the history it was given for each agent
        keep = np.flatnonzero(made.history_steps >= MIN_HISTORY_STEPS)
        return ModeForecast.from_prediction(frame, made, keep)


class ForecastHook:
    """A StepHook (see bridge.sim.run): forecasts on the 0.2 s grid, adds risk_forecast."""

    lockstep = False
    needs_scores = True  # it adds the forecast's columns to each step's scores

    def __init__(self, forecaster: Forecaster, engine, writer=None) -> None:
        self.forecaster = forecaster
        self.engine = engine  # EngineConfig: its field and forecast parameters
        self.writer = writer  # a PartWriter of FORECASTS_SCHEMA, or None
        self.history: collections.deque = collections.deque(maxlen=MAX_HISTORY)

    def before_step(self, session, step: int) -> None:
        pass

    def after_step(self, state, scores):
        from risknet.probabilistic import forecast_risk

        frame = state.frame
        if not on_grid(frame.time):
            return None
        self.history.append(frame)
        forecast = self.forecaster(list(self.history))
        risk = forecast_risk(frame, scores.pairs, forecast, self.engine.field, self.engine.forecast)
        for column in FORECAST_COLUMNS:  # risk_forecast and its variants
            scores.measures[column.name] = risk[column.name]
        if self.writer is not None and len(forecast.index):
            self.writer.append(forecast_rows(frame, forecast))
        return dataclasses.replace(state, forecast=forecast)

    def close(self, status: str) -> None:
        if self.writer is not None:
            self.writer.close()


class ForecastHookFactory:
    """A hook factory for ``execute_run`` (``RunSpec.forecast``); the run makes the
    forecaster first, before anything of the run is written, so a checkpoint that does
    not load fails the run cleanly."""

    def __init__(self, forecaster: Forecaster, store: bool) -> None:
        self.forecaster, self.store = forecaster, store

    def __call__(self, context) -> ForecastHook:
        writer = None
        if self.store:
            from bridge.store.layout import partition_dir
            from bridge.store.sinks import PartWriter

            folder = partition_dir(context.root, "forecasts", context.spec.scenario, context.run_id)
            if folder.exists():
                raise FileExistsError(f"run {context.run_id} already has data under {folder}")
            writer = PartWriter(folder, FORECASTS_SCHEMA, flush_steps=context.spec.flush_steps)
        return ForecastHook(self.forecaster, context.spec.engine, writer)
