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


def warm_up(config: EngineConfig | None = None) -> None:
    """Score a small made-up scene once, so that the compiled kernels are loaded (from
    numba's cache, ~0.45 s) before the first real frame: a caller with nothing else
    to do meanwhile (a run waiting for SUMO to start in its own process) calls it."""
    from risknet.frame import AgentKind

    kinds = [AgentKind.CAR, AgentKind.CAR, AgentKind.TRUCK, AgentKind.PEDESTRIAN, AgentKind.BICYCLE]
    frame = Frame.from_kinematics(
        step=0,
        time=0.0,
        agent_id=["a", "b", "c", "d", "e"],
        kind=[int(k) for k in kinds],
        x=[0.0, 12.0, 4.0, 8.0, -6.0],
        y=[0.0, 0.0, 3.5, 6.0, -3.0],
        heading=[0.0, 0.0, 0.1, -1.5, 3.0],
        speed=[10.0, 8.0, 9.0, 1.2, 4.0],
        length=[4.5, 4.5, 12.0, 0.5, 1.8],
        width=[1.8, 1.8, 2.5, 0.5, 0.6],
        lane=["l_0", "l_0", "l_1", "", "c_0"],
        lane_pos=[10.0, 22.0, 14.0, np.nan, 3.0],
        speed_limit=[13.9, 13.9, 13.9, np.nan, 13.9],
        leader_id=["b", "", "", "", ""],
        leader_gap=[7.5, np.nan, np.nan, np.nan, np.nan],
    )
    score_frame(frame, config)
