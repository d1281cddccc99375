"""Every setting of one run, typed, with its defaults written once.

Light on purpose (the engine's and the scenarios' modules are imported only when
a spec is made), so that the command line can build its parser from these
defaults without loading the simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from bridge.store.layout import DEFAULT_FLUSH_STEPS, check_run_id

if TYPE_CHECKING:
    from risknet.config import EngineConfig


def _default_engine() -> EngineConfig:
    from risknet.config import EngineConfig

    return EngineConfig()


DEFAULT_OUT = "risknet-data"
FORECAST_MODELS = ("learned", "cv", "ca")  # bridge.sim.forecast


class ForecastError(ValueError):
    """The run's forecast cannot be made (a checkpoint that does not load); one line."""


DEFAULT_DURATION_S = 60.0
DEFAULT_STEP_LENGTH_S = 0.1


@dataclass(frozen=True)
class RunSpec:
    """Every setting of one run; the command line and campaign files fill it in."""

    scenario: str
    params: dict = field(default_factory=dict)
    seed: int = 1
    duration: float = DEFAULT_DURATION_S  # [s] simulated, at most sumo_scenarios.MAX_DURATION_S
    step_length: float = DEFAULT_STEP_LENGTH_S  # [s]
    out: Path = Path(DEFAULT_OUT)
    sumo_args: tuple[str, ...] = ()
    engine: EngineConfig = field(default_factory=_default_engine)
    run_id: str | None = None
    # injected long-tail events (bridge.events: EventSpec or "KIND:p=v" strings)
    events: tuple = ()
    campaign: str | None = None  # the campaign this run belongs to (bridge.campaign)
    # steps per Parquet row group; a killed run loses at most one part file (4 groups)
    flush_steps: int = DEFAULT_FLUSH_STEPS
    # risk forecasting (bridge.sim.forecast): "learned" (the shipped predictor, or the
    # checkpoint ``forecast_checkpoint``), "cv" or "ca"; None: no forecast
    forecast: str | None = None
    forecast_checkpoint: str | None = None
    store_forecasts: bool = False  # also write the forecasts table (every mode)
    # SUMO's step without the GIL where libsumo allows it (bridge.sim.nogil_step);
    # False: the SWIG wrapper's call, which holds the GIL (and raises SumoError in
    # this process instead of ending it when SUMO fails inside a step)
    release_gil: bool = True

    def __post_init__(self) -> None:
        import sumo_scenarios

        try:
            sumo_scenarios.check_duration(self.duration)
            sumo_scenarios.check_seed(self.seed)
        except sumo_scenarios.ScenarioError as exc:
            raise ValueError(str(exc)) from None
        if not (math.isfinite(self.step_length) and 0 < self.step_length <= 10):
            raise ValueError(f"step length must be in (0, 10] seconds, got {self.step_length}")
        if self.run_id is not None:
            check_run_id(self.run_id)
        if self.forecast is not None:
            if self.forecast not in FORECAST_MODELS:
                raise ValueError(
                    f"forecast model {self.forecast!r}; allowed: {', '.join(FORECAST_MODELS)}"
                )
            if abs(0.2 / self.step_length - round(0.2 / self.step_length)) > 1e-6:
                raise ValueError(
                    f"forecasting needs a step length that divides 0.2 s, got {self.step_length}"
                )
            if self.engine is not None:
                check_forecast_params(self.engine.forecast)
        elif self.store_forecasts:
            raise ValueError("store_forecasts needs a forecast model")
        if isinstance(self.flush_steps, bool) or not (
            isinstance(self.flush_steps, int) and self.flush_steps > 0
        ):
            raise ValueError(f"flush_steps must be a positive integer, got {self.flush_steps!r}")


def check_forecast_params(params) -> None:
    """The run's forecasts come every 0.2 s, 25 steps (5 s) ahead (the predictor's grid,
    and the cv/ca models made on it): engine parameters asking other steps are refused
    here, not at the first forecast step."""
    from risknet.predict.dataset import DT, HORIZON

    if not math.isclose(params.dt_s, DT):
        raise ValueError(
            f"forecast.dt_s = {params.dt_s:g} s: a run's forecasts are made every {DT:g} s "
            "(the predictor's step); leave it at that"
        )
    if params.steps > HORIZON:
        raise ValueError(
            f"forecast.steps = {params.steps}: a run's forecasts reach {HORIZON} steps "
            f"({HORIZON * DT:g} s) ahead; ask at most {HORIZON}"
        )


__all__ = [
    "DEFAULT_DURATION_S",
    "DEFAULT_FLUSH_STEPS",
    "DEFAULT_OUT",
    "DEFAULT_STEP_LENGTH_S",
    "RunSpec",
]
