"""Core types of the risk engine: one time step of agents, and the scored pairs.

A :class:`Frame` is a struct of arrays, one numpy array of shape ``[N]`` per
field, for the N agents present at one step. It is immutable; construction
does no checking and :meth:`Frame.validate` does all of it, so hot paths can
build frames without paying for checks they do not need.

Conventions (the same in simulation, replay and client-supplied frames):

- positions ``x, y`` [m] are the centre of the agent's bounding box;
- ``heading`` [rad] follows the math convention: 0 = +x, counter-clockwise;
- ``vx, vy`` [m/s] is the velocity vector, ``speed`` = its norm [m/s];
- ``length`` along the heading and ``width`` across it [m];
- ``lane`` is a lane identifier (SUMO lane id in simulation), ``""`` where
  the agent is on no lane; ``lane_pos`` [m] is the distance of the front
  bumper along that lane, SUMO's convention (NaN where unknown);
- ``leader_id`` is the agent directly ahead in the same lane or the lane
  sequence ahead (SUMO's leader in simulation, highD's precedingId in
  replay), ``""`` for none or unknown; ``leader_gap`` [m] is the bumper-to-bumper
  gap to it (NaN without a leader). A frame without leader information gets
  same-lane leaders derived from ``lane``/``lane_pos`` (``risknet.leaders``);
- ``speed_limit`` [m/s] is the legal limit where the agent is, NaN if none.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from enum import IntEnum

import numpy as np


class AgentKind(IntEnum):
    """Road-user classes. Stored as int8 in a Frame, as the lower-case name in tables."""

    CAR = 0
    TRUCK = 1
    BUS = 2
    MOTORCYCLE = 3
    BICYCLE = 4
    PEDESTRIAN = 5

    @property
    def label(self) -> str:
        return self.name.lower()

    @classmethod
    def from_label(cls, label: str) -> AgentKind:
        try:
            return cls[label.upper()]
        except KeyError:
            allowed = ", ".join(k.label for k in cls)
            raise ValueError(f"unknown agent kind {label!r}; expected one of {allowed}") from None


KIND_LABELS: tuple[str, ...] = tuple(k.label for k in AgentKind)

# Typical masses [kg], used where the data gives none (SUMO has no mass for
# persons, and mass only as an emission parameter for vehicles). Car: a
# mid-size passenger car with driver; truck: a laden highD-size rigid/semi
# truck averaged over load states; bus: a city bus with passengers;
# motorcycle and bicycle include the rider.
DEFAULT_MASS_KG: dict[AgentKind, float] = {
    AgentKind.CAR: 1500.0,
    AgentKind.TRUCK: 15000.0,
    AgentKind.BUS: 13000.0,
    AgentKind.MOTORCYCLE: 300.0,
    AgentKind.BICYCLE: 90.0,
    AgentKind.PEDESTRIAN: 75.0,
}


def mass_for_kinds(kind: np.ndarray, table: dict[AgentKind, float] | None = None) -> np.ndarray:
    """Mass [kg] per agent from its kind (vectorised table lookup)."""
    table = DEFAULT_MASS_KG if table is None else table
    lookup = np.array([table[k] for k in AgentKind], dtype=np.float64)
    return lookup[np.asarray(kind, dtype=np.int64)]


_FLOAT_FIELDS = (
    "x",
    "y",
    "vx",
    "vy",
    "heading",
    "speed",
    "accel",
    "length",
    "width",
    "mass",
)


@dataclass(frozen=True, eq=False)
class Frame:
    """All agents at one time step; every array has shape ``[N]``.

    A Frame's arrays are not changed once it is built (make a new Frame with
    ``dataclasses.replace``): the engine keeps values derived from them on the
    Frame (``risknet.fast``)."""

    step: int
    time: float  # [s] simulation time
    agent_id: np.ndarray  # str (object or unicode)
    kind: np.ndarray  # int8 AgentKind
    x: np.ndarray  # [m] box centre
    y: np.ndarray  # [m]
    vx: np.ndarray  # [m/s]
    vy: np.ndarray  # [m/s]
    heading: np.ndarray  # [rad], 0 = +x, counter-clockwise
    speed: np.ndarray  # [m/s] >= 0
    accel: np.ndarray  # [m/s^2] longitudinal
    length: np.ndarray  # [m]
    width: np.ndarray  # [m]
    mass: np.ndarray  # [kg]
    lane: np.ndarray  # str, "" = on no lane
    lane_pos: np.ndarray  # [m] along the lane, NaN = unknown
    speed_limit: np.ndarray  # [m/s], NaN = none
    leader_id: np.ndarray  # str, "" = no leader known
    leader_gap: np.ndarray  # [m] bumper to bumper, NaN = no leader
    # bool [N]: driven by an external controller (bridge.control), not by SUMO; None:
    # no agent is (frames from replays and clients)
    controlled: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.agent_id.shape[0])

    def rows(self, lo: int, hi: int) -> Frame:
        """Agents ``lo:hi`` as a Frame of their own (views of this one's arrays)."""
        columns = {name: getattr(self, name)[lo:hi] for name in _ARRAY_FIELDS}
        controlled = None if self.controlled is None else self.controlled[lo:hi]
        return Frame(step=self.step, time=self.time, controlled=controlled, **columns)

    def __len__(self) -> int:
        return self.n

    @classmethod
    def from_kinematics(
        cls,
        *,
        step: int,
        time: float,
        agent_id,
        kind,
        x,
        y,
        heading,
        speed,
        length,
        width,
        accel=None,
        mass=None,
        lane=None,
        lane_pos=None,
        speed_limit=None,
        vx=None,
        vy=None,
        leader_id=None,
        leader_gap=None,
    ) -> Frame:
        """Build a frame from positions, heading and speed; fills what can be derived.

        The velocity vector defaults to ``speed`` along ``heading``; mass
        defaults to the kind's typical mass; accel to 0; lane to "" and the
        lane position and speed limit to NaN (unknown); leader to none.
        """
        agent_id = np.asarray(agent_id, dtype=object)
        n = agent_id.shape[0]
        kind = np.asarray(kind, dtype=np.int8)
        heading = np.asarray(heading, dtype=np.float64)
        speed = np.asarray(speed, dtype=np.float64)

        def floats(value, fill: float) -> np.ndarray:
            if value is None:
                return np.full(n, fill, dtype=np.float64)
            return np.asarray(value, dtype=np.float64)

        return cls(
            step=int(step),
            time=float(time),
            agent_id=agent_id,
            kind=kind,
            x=floats(x, np.nan),
            y=floats(y, np.nan),
            vx=speed * np.cos(heading) if vx is None else floats(vx, 0.0),
            vy=speed * np.sin(heading) if vy is None else floats(vy, 0.0),
            heading=heading,
            speed=speed,
            accel=floats(accel, 0.0),
            length=floats(length, np.nan),
            width=floats(width, np.nan),
            mass=mass_for_kinds(kind) if mass is None else floats(mass, np.nan),
            lane=np.full(n, "", dtype=object) if lane is None else np.asarray(lane, dtype=object),
            lane_pos=floats(lane_pos, np.nan),
            speed_limit=floats(speed_limit, np.nan),
            leader_id=np.full(n, "", dtype=object)
            if leader_id is None
            else np.asarray(leader_id, dtype=object),
            leader_gap=floats(leader_gap, np.nan),
        )

    def validate(self) -> None:
        """Raise ValueError naming the first problem: shapes, dtypes, values."""
        n = self.n
        for f in fields(self):
            if f.name in ("step", "time") or (f.name == "controlled" and self.controlled is None):
                continue
            arr = getattr(self, f.name)
            if not isinstance(arr, np.ndarray):
                raise ValueError(f"Frame.{f.name} must be a numpy array, got {type(arr).__name__}")
            if arr.shape != (n,):
                raise ValueError(f"Frame.{f.name} has shape {arr.shape}, expected ({n},)")
        if not np.isfinite(self.time):
            raise ValueError(f"Frame.time must be finite, got {self.time}")
        if self.kind.dtype != np.int8:
            raise ValueError(f"Frame.kind must be int8, got {self.kind.dtype}")
        if n and (self.kind.min() < 0 or self.kind.max() >= len(AgentKind)):
            raise ValueError("Frame.kind holds values outside AgentKind")
        for name in _FLOAT_FIELDS:
            arr = getattr(self, name)
            if arr.dtype != np.float64:
                raise ValueError(f"Frame.{name} must be float64, got {arr.dtype}")
            bad = ~np.isfinite(arr)
            if bad.any():
                first = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"Frame.{name} is not finite for agent {self.agent_id[first]!r}: {arr[first]}"
                )
        for name in ("lane_pos", "speed_limit", "leader_gap"):
            if getattr(self, name).dtype != np.float64:
                raise ValueError(f"Frame.{name} must be float64")
        if (self.speed < 0).any():
            raise ValueError("Frame.speed must be >= 0")
        if (self.length <= 0).any() or (self.width <= 0).any():
            raise ValueError("Frame.length and Frame.width must be > 0")
        if (self.mass <= 0).any():
            raise ValueError("Frame.mass must be > 0")
        if n and len(set(map(str, self.agent_id.tolist()))) != n:  # a set: no string sort
            raise ValueError("Frame.agent_id holds duplicate ids")


@dataclass(frozen=True, eq=False)
class PairIndex:
    """Ordered pairs into a Frame: ``i`` is the ego, ``j`` the other agent; shape ``[P]``."""

    i: np.ndarray  # int32
    j: np.ndarray  # int32

    @property
    def size(self) -> int:
        return int(self.i.shape[0])

    def __len__(self) -> int:
        return self.size

    @classmethod
    def empty(cls) -> PairIndex:
        return cls(np.empty(0, dtype=np.int32), np.empty(0, dtype=np.int32))


@dataclass(frozen=True, eq=False)
class PairScores:
    """The pairs of one Frame and one float64 array ``[P]`` per measure.

    ``measures`` maps a measure name (``field``, ``energy``, ``alpha_lon``,
    ``alpha_lat``, ``distance``, and the baselines as they land) to its values.
    A measure undefined for a pair is NaN.
    """

    frame: Frame
    pairs: PairIndex
    measures: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.measures[name]

    def ego_totals(self, measure: str = "field") -> np.ndarray:
        """Per-ego sum over its pairs (eq. 5 / 11 of the paper), shape ``[N]``."""
        values = self.measures[measure]
        if values.dtype == np.float32 and self.pairs.i.dtype == np.int32:  # as scored
            from risknet.fast import ego_totals_kernel  # (fast imports this module)

            # one compiled pass: bincount took ~0.3 ms for a batch's 26,000 pairs
            totals = np.zeros(self.frame.n, dtype=np.float64)
            ego_totals_kernel(self.pairs.i, values, totals)
            return totals
        finite = np.where(np.isfinite(values), values, 0.0)
        return np.bincount(self.pairs.i, weights=finite, minlength=self.frame.n).astype(np.float64)


_ARRAY_FIELDS = tuple(f.name for f in fields(Frame) if f.name not in ("step", "time", "controlled"))


def concat_frames(frames) -> tuple[Frame, np.ndarray]:
    """Several frames as one (their agents in order) and the row bounds ``[K + 1]`` of
    each frame's agents in it. The frame's ``step`` and ``time`` are the first's; the
    rows' own are in :class:`ScoredSteps`."""
    frames = list(frames)
    bounds = np.zeros(len(frames) + 1, dtype=np.int64)
    np.cumsum([f.n for f in frames], out=bounds[1:])
    columns = {name: np.concatenate([getattr(f, name) for f in frames]) for name in _ARRAY_FIELDS}
    controlled = None
    if any(f.controlled is not None for f in frames):
        controlled = np.concatenate([
            np.zeros(f.n, dtype=bool) if f.controlled is None else f.controlled for f in frames
        ])  # fmt: skip
    first = frames[0]
    return Frame(step=first.step, time=first.time, controlled=controlled, **columns), bounds


@dataclass(frozen=True, eq=False)
class ScoredSteps:
    """Consecutive steps scored in one engine call (``risknet.engine.score_frames``).

    ``scores`` holds every step's agents one after the other (rows
    ``agent_bounds[k]:agent_bounds[k + 1]`` are step k's, in its frame's order) and
    their pairs, sorted by (i, j), so step k's pairs are the contiguous rows
    ``pair_bounds[k]:pair_bounds[k + 1]``, exactly the pairs and values of scoring
    step k alone. A single step is its own scores (no copy)."""

    frames: tuple[Frame, ...]
    scores: PairScores
    agent_bounds: np.ndarray  # int64 [K + 1]
    pair_bounds: np.ndarray  # int64 [K + 1]

    @classmethod
    def of_one(cls, scores: PairScores) -> ScoredSteps:
        return cls(
            (scores.frame,),
            scores,
            np.array([0, scores.frame.n], dtype=np.int64),
            np.array([0, scores.pairs.size], dtype=np.int64),
        )

    def __len__(self) -> int:
        return len(self.frames)

    def step_scores(self, k: int) -> PairScores:
        """Step k's own scores (its frame, pair indices into it, the measures' rows)."""
        if len(self.frames) == 1:
            return self.scores
        lo, hi = int(self.pair_bounds[k]), int(self.pair_bounds[k + 1])
        first = np.int32(self.agent_bounds[k])
        pairs = self.scores.pairs
        return PairScores(
            frame=self.frames[k],
            pairs=PairIndex(pairs.i[lo:hi] - first, pairs.j[lo:hi] - first),
            measures={name: values[lo:hi] for name, values in self.scores.measures.items()},
        )

    def per_row(self, values, rows: str = "agents") -> np.ndarray:
        """One value per step (``values[K]``) repeated over that step's agent or pair rows."""
        bounds = self.agent_bounds if rows == "agents" else self.pair_bounds
        return np.repeat(np.asarray(values), np.diff(bounds))

    @property
    def steps(self) -> np.ndarray:
        return np.array([f.step for f in self.frames], dtype=np.int32)

    @property
    def times(self) -> np.ndarray:
        return np.array([f.time for f in self.frames], dtype=np.float64)
