"""Registry of risk measures: each computes one or more per-pair columns.

Every column declares its unit and its direction (``higher_is_riskier``), so
reports and alerts can rank any measure the same way. A measure is a pure,
vectorised function ``compute(frame, pairs, config) -> {column: array[P]}``.
The registry refuses duplicate measure or column names.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from risknet.field import interaction_field
from risknet.frame import Frame, PairIndex

if TYPE_CHECKING:
    from risknet.config import EngineConfig


@dataclass(frozen=True)
class Column:
    name: str
    unit: str
    higher_is_riskier: bool | None  # None: a part or context value, not a risk ranking
    description: str


@dataclass(frozen=True)
class Measure:
    name: str
    columns: tuple[Column, ...]
    compute: Callable[[Frame, PairIndex, EngineConfig], dict[str, np.ndarray]]
    """The reference implementation (numpy, float64): the definition the tests check."""
    fast: Callable[[Frame, PairIndex, EngineConfig], dict[str, np.ndarray]] | None = None
    """The compiled fast path (float32 results), equal to ``compute`` within float32."""


def _fast():
    """The compiled kernels, imported on first use (numba compiles or loads its cache then)."""
    from risknet import fast

    return fast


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


register(
    Measure(
        name="field",
        columns=(
            Column("field", "N", True, "RiskNet interaction force, eq. (11)"),
            Column("energy", "J", True, "relative kinetic energy of the pair, eq. (2)"),
            Column("alpha_lon", "1", None, "Doppler longitudinal factor, eq. (8)"),
            Column("alpha_lat", "1", None, "lateral attenuation factor, eq. (9)"),
            Column("distance", "m", False, "centre-to-centre distance r_ij, eq. (4)"),
        ),
        compute=lambda frame, pairs, config: interaction_field(frame, pairs, config.field),
        fast=lambda frame, pairs, config: _fast().field_columns(frame, pairs, config.field),
    )
)

# The baselines register themselves on import; importing them here makes the
# registry complete for anyone who imports it.
import risknet.baselines  # noqa: E402, F401
