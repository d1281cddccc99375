"""Score one Frame: select the interacting pairs, run every registered measure."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from risknet.config import EngineConfig
from risknet.frame import Frame, PairIndex, PairScores, ScoredSteps, concat_frames
from risknet.leaders import leaders_by_step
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


def score_frames(frames: Sequence[Frame], config: EngineConfig | None = None) -> ScoredSteps:
    """Every measure for several consecutive steps' frames in one call: the same pairs
    and values as :func:`score_frame` on each (compiled path), for one call's cost.

    On a small scene the numpy calls around the kernels, not the kernels, are most
    of a step's scoring (docs/performance.md): scoring tens of steps at once spreads
    them. The frames are concatenated; the grid keeps each step's agents apart, and
    each agent's leader is looked up within its own step."""
    config = config or EngineConfig()
    if len(frames) == 1:
        return ScoredSteps.of_one(score_frame(frames[0], config))
    from risknet.fast import grid_pairs

    frame, bounds = concat_frames(frames)
    counts = np.diff(bounds)
    group = np.repeat(np.arange(len(frames), dtype=np.int64), counts)
    pairs = grid_pairs(frame, config.neighbors, group)
    frame.__dict__["_leaders"] = leaders_by_step(frame, bounds)
    scores = score_frame(frame, config, pairs=pairs)
    pair_bounds = np.searchsorted(pairs.i, bounds).astype(np.int64)
    return ScoredSteps(tuple(frames), scores, bounds, pair_bounds)
