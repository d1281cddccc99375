"""A recording as engine-ready columns, and the Frames of its time steps.

The readers (``highd``, ``drone``) convert a recording into one
:class:`Recording`: one row per track and frame, sorted by frame, every value
already in the engine's conventions (box centres in metres with y up, heading
in radians from +x, kinds as AgentKind). :func:`frames` then cuts it into one
``Frame`` per frame: slices of the columns, no per-agent work.

Leaders: highD names each vehicle's preceding vehicle, so :class:`Recording`
carries ``leader`` (the leader's track id, -1 for none) and ``leader_gap``.
Where a format has no such column, each agent's leader is the nearest agent
ahead of it in its corridor (:func:`corridor_leaders`), per frame.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from bridge.recordings.errors import RecordingError, line_of
from risknet.frame import AgentKind, Frame, mass_for_kinds

#: a leader in the corridor: heading within this angle of the follower's [rad] ...
CORRIDOR_HEADING_RAD = np.deg2rad(30.0)
#: ... and its centre within half the two widths plus this of the follower's axis [m]
CORRIDOR_MARGIN_M = 0.5


@dataclass(frozen=True, eq=False)
class Recording:
    """One recording, one row per (track, frame), rows sorted by frame; arrays ``[R]``."""

    dataset: str  # highd, ind, round, exid
    recording_id: int
    frame_rate: float  # [Hz]
    frame: np.ndarray  # int64
    track: np.ndarray  # int64 track id
    kind: np.ndarray  # int8 AgentKind
    x: np.ndarray  # [m] box centre, y up
    y: np.ndarray  # [m]
    vx: np.ndarray  # [m/s]
    vy: np.ndarray  # [m/s]
    heading: np.ndarray  # [rad]
    accel: np.ndarray  # [m/s^2] along the heading
    length: np.ndarray  # [m]
    width: np.ndarray  # [m]
    lane: np.ndarray  # str, "" = unknown
    speed_limit: float  # [m/s], NaN = none
    leader: np.ndarray | None = None  # int64 track id of the leader, -1 = none
    leader_gap: np.ndarray | None = None  # [m] bumper to bumper, NaN = none
    source: dict = field(default_factory=dict)  # the file names, for messages and the run row

    @property
    def rows(self) -> int:
        return int(self.frame.shape[0])

    def time_of(self, frame: np.ndarray | int) -> np.ndarray | float:
        """[s] the time of a frame number: frame / frameRate (highD's frame 1 is 0.04 s)."""
        return np.asarray(frame) / self.frame_rate


def sort_by_frame(path, columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The columns (in the file's row order) reordered by (frame, track); refuses one
    track twice in one frame, naming the lines of ``path`` (1 = the header)."""
    order = np.lexsort((columns["track"], columns["frame"]))
    frame, track = columns["frame"][order], columns["track"][order]
    dup = np.flatnonzero((np.diff(frame) == 0) & (np.diff(track) == 0))
    if dup.size:
        k = dup[0]
        first, again = sorted((int(order[k]), int(order[k + 1])))
        raise RecordingError(
            f"{path}, line {line_of(path, again)}: track {int(track[k])} appears twice in "
            f"frame {int(frame[k])} (also on line {line_of(path, first)})"
        )
    return {name: values[order] for name, values in columns.items()}


def frame_stride(recording: Recording, step_length: float | None) -> int:
    """Frames per replayed step: 1, or ``step_length`` x frameRate when that is whole."""
    if step_length is None:
        return 1
    if not (math.isfinite(step_length) and step_length > 0):
        raise RecordingError(f"--step-length {step_length:g}: must be a positive number of seconds")
    ratio = step_length * recording.frame_rate
    stride = int(round(ratio))
    if stride < 1 or abs(ratio - stride) > 1e-6:
        raise RecordingError(
            f"--step-length {step_length:g}: not a whole number of frames at "
            f"{recording.frame_rate:g} Hz (use a multiple of {1 / recording.frame_rate:g} s)"
        )
    return stride


def find_rows(
    frame: np.ndarray, track: np.ndarray, want_frame: np.ndarray, want_track: np.ndarray
) -> np.ndarray:
    """The row of each (``want_frame``, ``want_track``) among the rows (``frame``,
    ``track``); -1 where ``want_track`` is negative (none) or has no such row. One sort
    and one binary search, no loop."""
    if frame.size == 0:
        return np.full(np.shape(want_track), -1, dtype=np.int64)
    # the key's stride covers every id asked for, so no key spills into the next frame
    width = int(max(track.max(), np.max(want_track, initial=0))) + 1
    key = frame * width + track
    order = np.argsort(key, kind="stable")
    want = want_frame * width + np.maximum(want_track, 0)
    row = order[np.clip(np.searchsorted(key[order], want), 0, key.size - 1)]
    return np.where((want_track >= 0) & (key[row] == want), row, -1)


@dataclass(frozen=True, eq=False)
class _FrameColumns:
    """The Frame columns that the recording does not hold as such, made once for all
    rows (each Frame is then slices only): arrays ``[R]``."""

    agent_id: np.ndarray  # object str
    speed: np.ndarray
    mass: np.ndarray
    lane_pos: np.ndarray  # NaN: no lane positions in a recording
    speed_limit: np.ndarray
    leader_id: np.ndarray | None  # object str, "" = none; None: corridor leaders
    leader_gap: np.ndarray | None


def _frame_columns(rec: Recording) -> _FrameColumns:
    ids = rec.track.astype(str).astype(object)
    leader_id = leader_gap = None
    if rec.leader is not None:
        # only leaders present in the same frame count (a highD id may point outside the
        # view); the leader's id is the same str object as its own row's id
        row = find_rows(rec.frame, rec.track, rec.frame, rec.leader)
        present = row >= 0
        leader_id = np.where(present, ids[np.maximum(row, 0)], "")
        leader_gap = np.where(present, rec.leader_gap, np.nan)
    return _FrameColumns(
        agent_id=ids,
        speed=np.hypot(rec.vx, rec.vy),
        mass=mass_for_kinds(rec.kind),
        lane_pos=np.full(rec.rows, np.nan),
        speed_limit=np.full(rec.rows, rec.speed_limit),
        leader_id=leader_id,
        leader_gap=leader_gap,
    )


def frames(
    recording: Recording,
    start_s: float | None = None,
    end_s: float | None = None,
    step_length: float | None = None,
) -> Iterator[Frame]:
    """One Frame per frame of the recording in [start_s, end_s] (every ``stride``-th
    frame with ``step_length``); step = the frame number, time = frame / frameRate."""
    starts, ends, firsts, keep = _kept_frames(recording, start_s, end_s, step_length)
    if not keep.any():
        return
    columns = _frame_columns(recording)
    for a, b, number in zip(starts[keep], ends[keep], firsts[keep], strict=True):
        yield _frame(recording, columns, slice(a, b), int(number))


def has_frames(recording: Recording, start_s=None, end_s=None, step_length=None) -> bool:
    """Whether :func:`frames` yields any (without building one)."""
    return bool(_kept_frames(recording, start_s, end_s, step_length)[3].any())


def _kept_frames(recording: Recording, start_s, end_s, step_length):
    """Each frame's rows ``[starts, ends)`` and number, and which of them are kept."""
    stride = frame_stride(recording, step_length)
    numbers = recording.frame
    bounds = np.flatnonzero(np.diff(numbers)) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [numbers.size]])
    firsts = numbers[starts] if numbers.size else np.empty(0, dtype=np.int64)
    times = recording.time_of(firsts)
    keep = firsts % stride == 0
    if start_s is not None:
        keep &= times >= start_s - 1e-9
    if end_s is not None:
        keep &= times <= end_s + 1e-9
    return starts, ends, firsts, keep


def _frame(rec: Recording, col: _FrameColumns, rows: slice, number: int) -> Frame:
    if col.leader_id is not None:
        leader_id, leader_gap = col.leader_id[rows], col.leader_gap[rows]
    else:
        index, leader_gap = corridor_leaders(
            rec.x[rows], rec.y[rows], rec.heading[rows], rec.length[rows], rec.width[rows],
            rec.kind[rows],
        )  # fmt: skip
        ids = col.agent_id[rows]
        leader_id = np.where(index >= 0, ids[np.maximum(index, 0)], "").astype(object)
    return Frame(
        step=number,
        time=float(rec.time_of(number)),
        agent_id=col.agent_id[rows],
        kind=rec.kind[rows],
        x=rec.x[rows],
        y=rec.y[rows],
        vx=rec.vx[rows],
        vy=rec.vy[rows],
        heading=rec.heading[rows],
        speed=col.speed[rows],
        accel=rec.accel[rows],
        length=rec.length[rows],
        width=rec.width[rows],
        mass=col.mass[rows],
        lane=rec.lane[rows],
        lane_pos=col.lane_pos[rows],
        speed_limit=col.speed_limit[rows],
        leader_id=leader_id,
        leader_gap=leader_gap,
    )


def corridor_leaders(x, y, heading, length, width, kind) -> tuple[np.ndarray, np.ndarray]:
    """Per agent: the index of the nearest agent ahead in its corridor (-1 for none) and
    the bumper gap [m]; one masked ``(N, N)`` computation.

    Ahead in the corridor: heading within ``CORRIDOR_HEADING_RAD`` of the follower's,
    centre ahead along the follower's heading and within half the two widths plus
    ``CORRIDOR_MARGIN_M`` of its axis. Pedestrians neither lead nor follow (as in
    ``risknet.leaders``). The gap is the distance along the follower's heading minus
    half the two lengths.
    """
    n = x.shape[0]
    if n < 2:
        return np.full(n, -1, dtype=np.int64), np.full(n, np.nan)
    c, s = np.cos(heading), np.sin(heading)
    dx = x[None, :] - x[:, None]
    dy = y[None, :] - y[:, None]
    along = dx * c[:, None] + dy * s[:, None]
    across = -dx * s[:, None] + dy * c[:, None]
    same_way = np.cos(heading[None, :] - heading[:, None]) >= np.cos(CORRIDOR_HEADING_RAD)
    road = kind != AgentKind.PEDESTRIAN
    ok = (
        same_way
        & (along > 0)
        & (np.abs(across) <= 0.5 * (width[:, None] + width[None, :]) + CORRIDOR_MARGIN_M)
        & road[:, None]
        & road[None, :]
    )
    np.fill_diagonal(ok, False)
    score = np.where(ok, along, np.inf)
    index = np.argmin(score, axis=1)
    found = np.isfinite(score[np.arange(n), index])
    gap = along[np.arange(n), index] - 0.5 * (length + length[index])
    return np.where(found, index, -1).astype(np.int64), np.where(found, gap, np.nan)
