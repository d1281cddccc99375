"""Leader-follower relations of a Frame, and which scored pairs are such relations.

The lane-based measures (TTC like SUMO's SSM device, THW, DRAC) are defined
only between a follower and its leader. The relation comes from the Frame's
lane information, not from guessing by angle:

- where the Frame carries ``leader_id``/``leader_gap`` (SUMO's leader across
  the lane sequence ahead, or a dataset's preceding vehicle), those are used;
- otherwise the leader is the nearest agent ahead on the same lane, by
  ``lane_pos`` (front bumper along the lane), and the gap is
  ``lane_pos[leader] - length[leader] - lane_pos[follower]``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from risknet.frame import AgentKind, Frame, PairIndex


@dataclass(frozen=True, eq=False)
class Leaders:
    """Per agent: index of its leader in the Frame (-1 = none) and the bumper gap [m]."""

    index: np.ndarray  # int64 [N]
    gap: np.ndarray  # float64 [N], NaN without a leader


def _from_ids(frame: Frame) -> Leaders:
    # A dict from id to row: ids are unique in a valid Frame, and hashing the few to
    # thousands of id strings costs less than sorting them as numpy strings.
    # (a leader's id is one of the frame's ids, taken from the same source.) dict(zip)
    # and map run in C: a comprehension and a generator cost a Python call per agent,
    # about 1.5 ms a step at 5,000 agents.
    row = dict(zip(frame.agent_id.tolist(), range(frame.n), strict=True))
    wanted = frame.leader_id.tolist()
    index = np.fromiter(map(row.get, wanted, itertools.repeat(-1)), dtype=np.int64, count=frame.n)
    gap = np.where(index >= 0, frame.leader_gap, np.nan)
    return Leaders(index=index, gap=gap)


def _same_lane(frame: Frame) -> Leaders:
    n = frame.n
    index = np.full(n, -1, dtype=np.int64)
    gap = np.full(n, np.nan)
    on_lane = (
        (frame.lane != "") & np.isfinite(frame.lane_pos) & (frame.kind != AgentKind.PEDESTRIAN)
    )
    rows = np.flatnonzero(on_lane)
    if rows.size < 2:
        return Leaders(index, gap)
    lanes = frame.lane[rows].astype(str)
    order = np.lexsort((frame.lane_pos[rows], lanes))
    sorted_rows = rows[order]
    same = lanes[order][1:] == lanes[order][:-1]
    follower, leader = sorted_rows[:-1][same], sorted_rows[1:][same]
    index[follower] = leader
    gap[follower] = frame.lane_pos[leader] - frame.length[leader] - frame.lane_pos[follower]
    return Leaders(index, gap)


def leaders(frame: Frame) -> Leaders:
    """The leader of every agent (given in the Frame, or derived from lanes).

    Frames concatenated from several steps carry theirs, found step by step
    (``risknet.engine.score_frames``): an id is unique within a step only."""
    given = frame.__dict__.get("_leaders")
    if given is not None:
        return given
    if frame.n and (frame.leader_id != "").any():
        return _from_ids(frame)
    return _same_lane(frame)


def leaders_by_step(frame: Frame, bounds: np.ndarray) -> Leaders:
    """:func:`leaders` of each step of several steps' frames concatenated (rows
    ``bounds[k]:bounds[k + 1]`` are step k's): each leader is looked up among its own
    step's agents, with one dict lookup per row for the whole batch."""
    n = frame.n
    counts = np.diff(bounds)
    given = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(frame.leader_id != "", out=given[1:])
    steps_with_ids = given[bounds[1:]] > given[bounds[:-1]]
    ids, leader_ids = frame.agent_id.tolist(), frame.leader_id.tolist()
    # dict.fromkeys and map run in C, without a Python call per row
    vocabulary = {word: k for k, word in enumerate(dict.fromkeys(ids))}
    code = np.fromiter(map(vocabulary.__getitem__, ids), dtype=np.int64, count=n)
    vocabulary[""] = -1  # no leader
    try:  # every leader is one of the batch's agents (SUMO's leaders are)
        wanted = np.fromiter(map(vocabulary.__getitem__, leader_ids), dtype=np.int64, count=n)
    except KeyError:
        wanted = np.fromiter((vocabulary.get(w, -1) for w in leader_ids), dtype=np.int64, count=n)
    step = np.repeat(np.arange(counts.size, dtype=np.int64), counts)
    words = len(vocabulary) + 1
    key = step * words + code  # an agent's (step, id): unique in a valid batch
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    wanted_key = step * words + wanted
    at = np.minimum(np.searchsorted(sorted_key, wanted_key), max(n - 1, 0))
    found = (wanted >= 0) & (sorted_key[at] == wanted_key) if n else np.zeros(0, bool)
    index = np.where(found, order[at], -1)
    gap = np.where(index >= 0, frame.leader_gap, np.nan)
    for k in np.flatnonzero(~steps_with_ids & (counts > 0)):  # no leader given: by lane
        lo, hi = int(bounds[k]), int(bounds[k + 1])
        own = _same_lane(frame.rows(lo, hi))
        index[lo:hi] = np.where(own.index >= 0, own.index + lo, -1)
        gap[lo:hi] = own.gap
    return Leaders(index=index, gap=gap)


@dataclass(frozen=True, eq=False)
class FollowingPairs:
    """For each scored pair: is it a follower/leader pair, who follows, the gap."""

    mask: np.ndarray  # bool [P]
    follower: np.ndarray  # int64 [P] index into the Frame (valid where mask)
    leader: np.ndarray  # int64 [P]
    gap: np.ndarray  # float64 [P], NaN where not a following pair


def following_pairs(frame: Frame, pairs: PairIndex, lead: Leaders | None = None) -> FollowingPairs:
    """Mark the pairs (in either order) where one agent is the other's leader."""
    lead = lead or leaders(frame)
    i, j = pairs.i.astype(np.int64), pairs.j.astype(np.int64)
    i_follows = lead.index[i] == j
    j_follows = lead.index[j] == i
    mask = i_follows | j_follows
    follower = np.where(i_follows, i, j)
    leader = np.where(i_follows, j, i)
    gap = np.where(mask, lead.gap[follower], np.nan)
    return FollowingPairs(mask=mask, follower=follower, leader=leader, gap=gap)
