"""Registry of risk measures: each computes one or more per-pair columns.

Every column declares its unit and its direction (``higher_is_riskier``), so
reports and alerts can rank any measure the same way. A measure is a pure,
vectorised function ``compute(frame, pairs, config) -> {column: array[P]}``
(see ``risknet.measure_types``). The registry is built here from one explicit
list, ``ALL_MEASURES``, whose order is the column order of the ``pairs``
table; it refuses duplicate measure or column names.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from risknet.baselines import drf, lane, rss, ttc2d
from risknet.field import interaction_field
from risknet.frame import Frame, PairIndex
from risknet.measure_types import Column, Measure

if TYPE_CHECKING:
    from risknet.config import EngineConfig

__all__ = [
    "ALL_MEASURES",
    "COLUMNS",
    "FORECAST_COLUMNS",
    "MEASURES",
    "Column",
    "Measure",
    "register",
]


def field_measures(frame: Frame, pairs: PairIndex, config: EngineConfig) -> dict[str, np.ndarray]:
    return interaction_field(frame, pairs, config.field)


def field_fast(frame: Frame, pairs: PairIndex, config: EngineConfig) -> dict[str, np.ndarray]:
    # imported on first use: numba compiles the kernels or loads its cache then
    from risknet import fast

    return fast.field_columns(frame, pairs, config.field)


FIELD = Measure(
    name="field",
    columns=(
        Column("field", "N", True, "RiskNet interaction force, eq. (11)"),
        Column("energy", "J", True, "relative kinetic energy of the pair, eq. (2)"),
        Column("alpha_lon", "1", None, "Doppler longitudinal factor, eq. (8)"),
        Column("alpha_lat", "1", None, "lateral attenuation factor, eq. (9)"),
        Column("distance", "m", False, "centre-to-centre distance r_ij, eq. (4)"),
    ),
    compute=field_measures,
    fast=field_fast,
)

ALL_MEASURES: tuple[Measure, ...] = (
    FIELD,
    lane.MEASURE,
    ttc2d.MEASURE,
    rss.MEASURE,
    drf.MEASURE,
)
"""Every measure, in the column order of the ``pairs`` table (a public contract:
the Parquet column order follows it; append new measures at the end)."""

MEASURES: dict[str, Measure] = {}
COLUMNS: dict[str, Column] = {}


def register(measure: Measure) -> Measure:
    if measure.name in MEASURES:
        raise ValueError(f"measure {measure.name!r} is already registered")
    clash = [c.name for c in measure.columns if c.name in COLUMNS]
    if clash:
        raise ValueError(f"measure {measure.name!r} redefines columns {clash}")
    MEASURES[measure.name] = measure
    for column in measure.columns:
        COLUMNS[column.name] = column
    return measure


for _measure in ALL_MEASURES:
    register(_measure)
del _measure

RISK_FORECAST = Column(
    "risk_forecast",
    "N/kg",  # the default unit mass; N with forecast mass = "reduced"
    True,
    "expected RiskNet field over the forecast horizon, R_ij of eq. (29) "
    "(risknet.probabilistic; N with forecast mass = reduced); null on steps without a forecast",
)
RISK_FORECAST_CLOSING = Column(
    "risk_forecast_closing",
    "N/kg",  # as risk_forecast
    True,
    "the forecast risk with the closing component of the relative velocity only "
    "(risknet.probabilistic; N with forecast mass = reduced); null on steps without a forecast",
)
#: Columns that are not computed by ``score_frame`` at every step but added to a
#: step's scores by the run's forecast (``bridge.sim.forecast``); they follow the
#: measures' columns in the ``pairs`` table and are null where no forecast was made.
FORECAST_COLUMNS: tuple[Column, ...] = (RISK_FORECAST, RISK_FORECAST_CLOSING)
for _column in FORECAST_COLUMNS:
    COLUMNS[_column.name] = _column
del _column
