"""Score one Frame: select the interacting pairs, run every registered measure."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from risknet.config import EngineConfig
from risknet.frame import Frame, PairIndex, PairScores
from risknet.measures import MEASURES
from risknet.neighbors import interacting_pairs


def score_frame(
    frame: Frame,
    config: EngineConfig | None = None,
    measures: Sequence[str] | None = None,
    pairs: PairIndex | None = None,
) -> PairScores:
    """All measures (or the named ones) for the interacting pairs of ``frame``."""
    config = config or EngineConfig()
    if pairs is None:
        pairs = interacting_pairs(frame, config.neighbors)
    names = list(MEASURES) if measures is None else list(measures)
    columns: dict[str, np.ndarray] = {}
    for name in names:
        try:
            measure = MEASURES[name]
        except KeyError:
            raise ValueError(f"unknown measure {name!r}; known: {sorted(MEASURES)}") from None
        columns.update(measure.compute(frame, pairs, config))
    return PairScores(frame=frame, pairs=pairs, measures=columns)
