"""Road-user classes of the drone datasets, mapped onto the engine's AgentKind.

highD has ``Car``/``Truck``; inD ``car``, ``truck_bus``, ``bicycle``,
``pedestrian``; rounD and exiD add ``van``, ``trailer``, ``bus``, ``motorcycle``.
The engine has no van or trailer class: a van is scored as a car and a trailer
(a truck's articulated part, tracked on its own) as a truck; ``truck_bus`` as a
truck. Matching ignores case, so our own exports (engine labels) read back.
"""

from __future__ import annotations

import numpy as np

from bridge.recordings.errors import RecordingError, line_of
from risknet.frame import AgentKind

CLASS_TO_KIND: dict[str, AgentKind] = {
    "car": AgentKind.CAR,
    "van": AgentKind.CAR,
    "truck": AgentKind.TRUCK,
    "trailer": AgentKind.TRUCK,
    "truck_bus": AgentKind.TRUCK,
    "bus": AgentKind.BUS,
    "motorcycle": AgentKind.MOTORCYCLE,
    "bicycle": AgentKind.BICYCLE,
    "pedestrian": AgentKind.PEDESTRIAN,
}

# [m] (length, width) for tracks published with a size of 0 (inD/rounD give
# pedestrians and often bicycles no box): typical sizes, so that the engine's
# boxes are never empty.
DEFAULT_SIZE_M: dict[AgentKind, tuple[float, float]] = {
    AgentKind.CAR: (4.5, 1.8),
    AgentKind.TRUCK: (12.0, 2.5),
    AgentKind.BUS: (12.0, 2.5),
    AgentKind.MOTORCYCLE: (2.2, 0.8),
    AgentKind.BICYCLE: (1.8, 0.6),
    AgentKind.PEDESTRIAN: (0.5, 0.5),
}


def kinds_of_classes(path, classes: np.ndarray) -> np.ndarray:
    """int8 kinds for the ``class`` column of the tracksMeta file at ``path``; an unknown
    label is refused with its line (1 = the header)."""
    labels = np.char.lower(np.asarray(classes, dtype=str))
    unique, inverse = np.unique(labels, return_inverse=True)
    table = np.array([CLASS_TO_KIND.get(str(u), -1) for u in unique], dtype=np.int16)
    kinds = table[inverse.reshape(-1)]
    bad = np.flatnonzero(kinds < 0)
    if bad.size:
        raise RecordingError(
            f"{path}, line {line_of(path, int(bad[0]))}: unknown class "
            f"{str(classes[bad[0]])!r} in "
            f"column 'class' (known: {', '.join(sorted(CLASS_TO_KIND))})"
        )
    return kinds.astype(np.int8)


def fill_sizes(kind: np.ndarray, length: np.ndarray, width: np.ndarray) -> None:
    """Replace sizes <= 0 (or NaN) by the kind's typical size, in place."""
    defaults = np.array([DEFAULT_SIZE_M[k] for k in AgentKind], dtype=np.float64)
    bad_l = ~(length > 0)
    bad_w = ~(width > 0)
    length[bad_l] = defaults[kind[bad_l].astype(np.int64), 0]
    width[bad_w] = defaults[kind[bad_w].astype(np.int64), 1]
