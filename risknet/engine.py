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
    reference: bool = False,
) -> PairScores:
    """All measures (or the named ones) for the interacting pairs of ``frame``.

    By default the compiled fast path computes each measure that has one
    (float32 results); ``reference=True`` uses the numpy reference
    implementations (float64), the definitions the tests check by hand.
    """
    config = config or EngineConfig()
    if pairs is None:
        pairs = interacting_pairs(frame, config.neighbors, reference=reference)
    names = list(MEASURES) if measures is None else list(measures)
    columns: dict[str, np.ndarray] = {}
    for name in names:
        try:
            measure = MEASURES[name]
        except KeyError:
            raise ValueError(f"unknown measure {name!r}; known: {sorted(MEASURES)}") from None
        compute = measure.compute if reference or measure.fast is None else measure.fast
        columns.update(compute(frame, pairs, config))
    return PairScores(frame=frame, pairs=pairs, measures=columns)
