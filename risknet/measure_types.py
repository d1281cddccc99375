"""The description of a risk measure: its columns (unit, direction) and its functions.

A measure is a pure, vectorised function ``compute(frame, pairs, config) ->
{column: array[P]}``, optionally with a compiled ``fast`` twin. The modules
that define measures (``risknet.baselines.*``, the field in
``risknet.measures``) build :class:`Measure` values from these types only;
``risknet.measures`` collects them into the registry, in one explicit list.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from risknet.config import EngineConfig
    from risknet.frame import Frame, PairIndex

Compute = Callable[["Frame", "PairIndex", "EngineConfig"], dict[str, np.ndarray]]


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
    compute: Compute
    """The reference implementation (numpy, float64): the definition the tests check."""
    fast: Compute | None = None
    """The compiled fast path (float32 results), equal to ``compute`` within float32."""
