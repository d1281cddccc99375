"""Alarms, alarm episodes and false-alarm counts, vectorised over pairs and steps.

The definitions are those of docs/evaluation.md:

- a pair is unordered: its risk score at a step is the more dangerous of its
  two ordered rows (the field, DRF and the RSS margins are not symmetric);
- an alarm is a step whose score is at or beyond the threshold (scores are
  oriented so that larger is more dangerous, ``bridge.report.measures``);
- an alarm episode is a maximal run of a pair's alarm steps joined across
  gaps under 1 s: two alarm steps k steps apart belong to one episode when the
  k - 1 steps between them last less than 1 s (at 0.1 s steps: k <= 10).

Equal false-alarm thresholds need the episode count of every measure at every
threshold. That count has a closed form: a step i starts an episode at
threshold th exactly when ``score_i >= th > m_i``, where ``m_i`` is the pair's
largest score over the ``join`` steps before i (``preceding_max``). So
``episodes(th) = #{score_i >= th} - #{m_i >= th}`` over the steps with
``score_i > m_i``, and two histograms of those values over an order-preserving
binning of float32 (``EpisodeHistogram``, 2^18 bins, fixed size) give the exact
count at every bin edge however many runs are added: memory stays bounded on a
campaign of any size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: [s] alarm steps closer than this (the time without alarm between them) join
JOIN_GAP_S = 1.0
#: [s] tolerance of time comparisons (times are multiples of the step length)
TIME_EPS_S = 1e-6


@dataclass
class PairSeries:
    """One run's unordered pairs, one row per pair and step, sorted by (key, step)."""

    key: np.ndarray  # int64: lower code << 32 | higher code
    step: np.ndarray  # int64
    time: np.ndarray  # float64 [s]
    risk: dict[str, np.ndarray]  # measure -> float64 score (larger = more dangerous)

    @property
    def size(self) -> int:
        return int(self.key.size)

    def take(self, rows: np.ndarray) -> PairSeries:
        return PairSeries(
            self.key[rows], self.step[rows], self.time[rows],
            {m: v[rows] for m, v in self.risk.items()},
        )  # fmt: skip


def pair_key(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The unordered key of two code arrays (either order gives the same key)."""
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    return (np.minimum(a, b) << 32) | np.maximum(a, b)


def pair_series(
    ego: np.ndarray, other: np.ndarray, step: np.ndarray, time: np.ndarray, risk: dict
) -> PairSeries:
    """Fold ordered pair rows into unordered pairs per step (the more dangerous score)."""
    key = pair_key(ego, other)
    step = np.asarray(step, np.int64)
    order = np.lexsort((step, key))
    key, step = key[order], step[order]
    if key.size == 0:
        return PairSeries(key, step, np.asarray(time, np.float64)[order], {
            m: np.asarray(v, np.float64)[order] for m, v in risk.items()
        })  # fmt: skip
    new = np.ones(key.size, bool)
    new[1:] = (key[1:] != key[:-1]) | (step[1:] != step[:-1])
    starts = np.flatnonzero(new)
    return PairSeries(
        key[starts],
        step[starts],
        np.asarray(time, np.float64)[order][starts],
        {m: np.maximum.reduceat(np.asarray(v, np.float64)[order], starts) for m, v in risk.items()},
    )


def join_steps(step_length_s: float, gap_s: float = JOIN_GAP_S) -> int:
    """The largest k such that two alarm steps k steps apart join: (k - 1) dt < gap_s."""
    return max(1, math.ceil(gap_s / step_length_s + 1 - 1e-9) - 1)


def episode_starts(key: np.ndarray, step: np.ndarray, alarm: np.ndarray, join: int) -> np.ndarray:
    """Row indices (into rows sorted by key, step) of the alarm steps that start an episode."""
    rows = np.flatnonzero(alarm)
    if rows.size == 0:
        return rows
    k, s = key[rows], step[rows]
    start = np.ones(rows.size, bool)
    start[1:] = (k[1:] != k[:-1]) | (s[1:] - s[:-1] > join)
    return rows[start]


def count_episodes(series: PairSeries, measure: str, threshold_score: float, join: int) -> int:
    alarm = series.risk[measure] >= threshold_score
    return int(episode_starts(series.key, series.step, alarm, join).size)


def preceding_max(key: np.ndarray, step: np.ndarray, score: np.ndarray, join: int) -> np.ndarray:
    """Per row, the largest score of the same pair over the ``join`` steps before it
    (-inf where there is none). Rows sorted by key, step: those steps are among the
    ``join`` rows before."""
    out = np.full(score.size, -np.inf)
    for k in range(1, min(join, score.size - 1) + 1):
        near = (key[k:] == key[:-k]) & (step[k:] - step[:-k] <= join)
        out[k:] = np.where(near, np.maximum(out[k:], score[:-k]), out[k:])
    return out


# -- false alarms at every threshold -----------------------------------------------------

HIST_BITS = 18
_SHIFT = 32 - HIST_BITS


def order_keys(score: np.ndarray) -> np.ndarray:
    """float32 values as uint32 keys in the same order (-inf lowest, +inf highest)."""
    bits = np.ascontiguousarray(score, dtype=np.float32).view(np.uint32)
    negative = (bits >> np.uint32(31)).astype(bool)
    return np.where(negative, ~bits, bits | np.uint32(0x80000000))


def bin_floor(bins: np.ndarray) -> np.ndarray:
    """The smallest float32 (as float64) of each bin of :func:`order_keys` >> shift."""
    keys = np.asarray(bins, np.uint32) << np.uint32(_SHIFT)
    positive = (keys >> np.uint32(31)).astype(bool)
    bits = np.where(positive, keys & np.uint32(0x7FFFFFFF), ~keys).astype(np.uint32)
    with np.errstate(invalid="ignore"):  # the NaN bit patterns (signalling ones warn)
        return bits.view(np.float32).astype(np.float64)


class EpisodeHistogram:
    """Episode counts of one measure at every bin edge, summed over runs."""

    def __init__(self) -> None:
        self.starts = np.zeros(1 << HIST_BITS, np.int64)
        self.blocked = np.zeros(1 << HIST_BITS, np.int64)

    def add(self, series: PairSeries, measure: str, join: int) -> None:
        score = series.risk[measure]
        before = preceding_max(series.key, series.step, score, join)
        rising = score > before
        n = 1 << HIST_BITS
        self.starts += np.bincount(order_keys(score[rising]) >> _SHIFT, minlength=n)
        self.blocked += np.bincount(order_keys(before[rising]) >> _SHIFT, minlength=n)

    def episodes_at_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(threshold score of each finite bin edge, episodes at it), edges ascending."""
        at_or_above = np.cumsum(self.starts[::-1])[::-1] - np.cumsum(self.blocked[::-1])[::-1]
        edges = bin_floor(np.arange(1 << HIST_BITS))
        finite = np.isfinite(edges)
        return edges[finite], at_or_above[finite]

    def matching_threshold(self, target_episodes: float) -> tuple[float, int]:
        """The most permissive bin edge whose episode count is closest to the target:
        (threshold score, episodes there)."""
        edges, episodes = self.episodes_at_edges()
        miss = np.abs(episodes - target_episodes)
        best = np.flatnonzero(miss == miss.min())[0]  # edges ascend: the lowest score
        return float(edges[best]), int(episodes[best])


# -- windows and events --------------------------------------------------------------------


def window_maxima(series: PairSeries, measure: str, window_steps: int) -> np.ndarray:
    """Every pair cut into consecutive windows of ``window_steps`` steps from its first
    scored step; the most dangerous score of each window."""
    if series.size == 0:
        return np.empty(0)
    key, step = series.key, series.step
    first = np.ones(key.size, bool)
    first[1:] = key[1:] != key[:-1]
    pair_start = np.flatnonzero(first)
    first_step = np.repeat(step[pair_start], np.diff(np.append(pair_start, key.size)))
    block = (step - first_step) // window_steps
    new = first.copy()
    new[1:] |= block[1:] != block[:-1]
    return np.maximum.reduceat(series.risk[measure], np.flatnonzero(new))


@dataclass(frozen=True)
class Detection:
    detected: bool
    lead_time_s: float  # NaN when not detected
    steady_share: float  # share of steps in alarm over [first alarm, conflict]
    episodes: int  # alarm episodes over [first alarm, conflict]


def detect(
    time: np.ndarray,
    step: np.ndarray,
    score: np.ndarray,
    threshold_score: float,
    start_time: float,
    conflict_time: float,
    step_length_s: float,
    join: int,
) -> Detection:
    """Detection, lead time and steadiness of one event from its actor-target pair's
    series (one row per scored step, in time order)."""
    inside = (time >= start_time - JOIN_GAP_S - TIME_EPS_S) & (time <= conflict_time + TIME_EPS_S)
    alarm = inside & (score >= threshold_score)
    if not alarm.any():
        return Detection(False, math.nan, math.nan, 0)
    first = int(np.flatnonzero(alarm)[0])
    first_time = float(time[first])
    # the steps of the grid from the first alarm up to the last one at or before the
    # conflict (which may fall between two steps of a coarser grid, e.g. the forecast's)
    steps = math.floor((conflict_time - first_time) / step_length_s + TIME_EPS_S) + 1
    alarm_steps = step[alarm]  # every alarm step in the window is at or after the first
    gaps = np.diff(alarm_steps)
    return Detection(
        True,
        max(0.0, conflict_time - first_time),
        float(alarm_steps.size / max(steps, 1)),
        int(1 + np.count_nonzero(gaps > join)),
    )


def window_score(
    time: np.ndarray, score: np.ndarray, start_time: float, conflict_time: float
) -> float:
    """The most dangerous score over [start, conflict] (-inf if the pair was not scored)."""
    inside = (time >= start_time - TIME_EPS_S) & (time <= conflict_time + TIME_EPS_S)
    return float(score[inside].max()) if inside.any() else -math.inf
