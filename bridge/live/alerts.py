"""Alert rules on pair measures, and the tracker that raises and clears them per pair."""

from __future__ import annotations

import bisect
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bridge.live.options import (
    DEFAULT_ALERTS,
    ZenohConfigError,
)
from bridge.store.tables import (
    Vocabulary,
)
from risknet.frame import KIND_LABELS, PairScores, ScoredSteps

if TYPE_CHECKING:
    pass


# Up to this many rows past a rule's clear level in a batch, they are keyed in Python
# (see AlertTracker._few_hot_pairs); more, with numpy.
FEW_HOT_ROWS = 32

_RULE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(>=|<=|>|<)\s*([^:\s]+)\s*(?::\s*(\S+))?\s*$")


@dataclass(frozen=True)
class AlertRule:
    """Raise when ``column`` crosses ``threshold``; clear when it is back past ``clear``.

    ``higher_is_riskier``: raise at ``value >= threshold`` and clear at
    ``value < clear`` (clear <= threshold), else raise at ``value <=
    threshold`` and clear at ``value > clear`` (clear >= threshold).
    """

    column: str
    threshold: float
    clear: float
    higher_is_riskier: bool

    @classmethod
    def parse(cls, text: str, columns: Iterable[str] | None = None) -> AlertRule:
        """``MEASURE>LEVEL[:CLEAR]`` or ``MEASURE<LEVEL[:CLEAR]``, e.g. ``field>20000:10000``.

        Without ``CLEAR`` the alert clears half the level's size back on the safe
        side: at half a positive level (``>``) or 1.5 times it (``<``); at 1.5 times
        a negative level (``>``) or half of it (``<``), e.g. ``rss_lon_margin<-0.5``
        clears above -0.25.
        """
        from risknet.measures import COLUMNS

        match = _RULE.match(text)
        if not match:
            raise ZenohConfigError(
                f"--alert {text!r}: expected MEASURE>LEVEL[:CLEAR] or MEASURE<LEVEL[:CLEAR]"
            )
        name, op, level, clear = match.groups()
        known = list(COLUMNS if columns is None else columns)
        if name not in known:
            raise ZenohConfigError(f"--alert {text!r}: unknown measure {name!r}; known: {known}")
        try:
            threshold = float(level)
            clear_value = float(clear) if clear is not None else None
        except ValueError:
            raise ZenohConfigError(f"--alert {text!r}: levels must be numbers") from None
        higher = op.startswith(">")
        if clear_value is None:  # half the level's size back on the safe side, any sign
            clear_value = threshold - 0.5 * abs(threshold) * (1 if higher else -1)
        if not (math.isfinite(threshold) and math.isfinite(clear_value)):
            raise ZenohConfigError(f"--alert {text!r}: levels must be finite")
        if (higher and clear_value > threshold) or (not higher and clear_value < threshold):
            raise ZenohConfigError(
                f"--alert {text!r}: the clear level must be on the safe side of the alert level"
            )
        return cls(name, threshold, clear_value, higher)

    def past(self, values: np.ndarray, level: float) -> np.ndarray:
        """Which values are at or beyond ``level`` on the risky side."""
        return values >= level if self.higher_is_riskier else values <= level

    def describe(self) -> str:
        op = ">" if self.higher_is_riskier else "<"
        return f"{self.column}{op}{self.threshold:g}:{self.clear:g}"


def default_alert_rules(columns: Iterable[str] | None = None) -> list[AlertRule]:
    from risknet.measures import COLUMNS

    known = set(COLUMNS if columns is None else columns)
    return [
        AlertRule.parse(text, columns=known)
        for text in DEFAULT_ALERTS
        if _RULE.match(text).group(1) in known
    ]


@dataclass
class _Active:
    alert_id: int
    since_step: int
    since_time: float
    peak: float
    value: float
    ego_id: str
    other_id: str
    undefined_since: float | None = None  # [s] when its value became undefined (NaN)


#: [s] an open alert whose pair's value turns undefined (NaN: the TTC of two vehicles no
#: longer follower and leader, as at a collision) stays open this long before it clears
#: as "undefined": the value coming and going must not raise and clear it every step
UNDEFINED_GRACE_S = 1.0


class AlertTracker:
    """Hysteresis per unordered pair and rule: one conflict is one ``raised`` and one ``cleared``.

    Per step the work is vectorised over the pairs (one comparison per rule,
    then set operations on integer pair keys); Python touches only the alerts
    that change (raised or cleared) and the ones active. A rule keeps at most
    ``max_active`` alerts open; further crossings are counted as suppressed.
    """

    def __init__(self, rules: Sequence[AlertRule], run_id: str, max_active: int = 1000) -> None:
        self.rules = list(rules)
        self.run_id = run_id
        self.max_active = max_active
        # by rule, not by measure: two rules on one measure (two levels) each keep theirs
        self.active: list[dict[int, _Active]] = [{} for _ in self.rules]
        self._ids = Vocabulary()  # stable codes of the agent ids (pair keys are built from them)
        self._next_id = 1
        self.raised = 0
        self.cleared = 0
        self.suppressed = 0

    @property
    def open_alerts(self) -> int:
        return sum(len(a) for a in self.active)

    def update(self, scores: PairScores) -> list[dict]:
        """One step's messages: the alerts it raises and clears."""
        bounds = np.array([0, scores.pairs.size], dtype=np.int64)
        return self._update(scores, (scores.frame,), bounds, (0,))[0]

    def update_steps(self, batch: ScoredSteps) -> list[list[dict]]:
        """:meth:`update` for each step of ``batch`` in turn (each step's messages):
        the rows past each rule's clear level are found and keyed for all the steps at
        once, and Python visits only the steps with such rows or an alert open."""
        return self._update(batch.scores, batch.frames, batch.pair_bounds, batch.agent_bounds)

    def _update(self, scores: PairScores, frames, bounds, first_agent) -> list[list[dict]]:
        """``scores`` holds the steps' pairs one step after the other (step k's are rows
        ``bounds[k]:bounds[k + 1]``, their agents in ``scores.frame`` from row
        ``first_agent[k]`` on); ``frames[k]`` is step k's own frame (its step, time and
        agents)."""
        hot = {
            n: self._hot_pairs(rule, scores, bounds)
            for n, rule in enumerate(self.rules)
            if rule.column in scores.measures
        }
        out = []
        for k, frame in enumerate(frames):
            messages: list[dict] = []
            present: set | None = None  # step k's agent ids, once a clear needs them
            for n, (keys, rows, values, at) in hot.items():
                lo, hi = int(at[k]), int(at[k + 1])
                if lo == hi and not self.active[n]:
                    continue
                step_rows = (int(bounds[k]), int(bounds[k + 1]), int(first_agent[k]))
                present = self._advance(n, keys[lo:hi], rows[lo:hi], values[lo:hi], scores,
                                        frame, present, messages, step_rows)  # fmt: skip
            out.append(messages)
        return out

    def _hot_pairs(self, rule: AlertRule, scores: PairScores, bounds: np.ndarray):
        """Each step's unordered pairs past ``rule``'s clear level: their keys, the row
        of the riskier order and its value, in row order (so by step), and the bounds
        ``[K + 1]`` of each step's pairs in them. Row order, not key order: the keys'
        codes depend on which ids came first, and so on how the steps were batched."""
        values = scores.measures[rule.column]
        rows = np.flatnonzero(rule.past(values, rule.clear))
        if rows.size <= FEW_HOT_ROWS:
            return self._few_hot_pairs(rule, scores, bounds, rows, values[rows])
        step = np.searchsorted(bounds, rows, side="right") - 1
        keys = self._pair_keys(scores, rows)
        hot_values = values[rows]
        # One row per unordered pair and step: the riskier of its two orders.
        risk = -hot_values if rule.higher_is_riskier else hot_values
        order = np.lexsort((risk, keys, step))
        sorted_keys, sorted_step = keys[order], step[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = (sorted_keys[1:] != sorted_keys[:-1]) | (sorted_step[1:] != sorted_step[:-1])
        pick = np.sort(order[first])
        at = np.searchsorted(step[pick], np.arange(len(bounds)), side="left")
        return keys[pick], rows[pick], hot_values[pick], at

    def _few_hot_pairs(self, rule, scores, bounds, rows, hot_values):
        """:meth:`_hot_pairs` for a few rows, in Python: the same result (ids coded in
        the same order, ties to the earlier row), without its dozen numpy calls, which
        cost more than the rows: the default city, scored about a step at a time in the
        background, spent more on its two alert rules than on Parquet."""
        frame, pairs = scores.frame, scores.pairs
        rows_l, values_l = rows.tolist(), hot_values.tolist()
        ids, code = frame.agent_id, self._ids.code
        ci = [code(ids[a]) for a in pairs.i[rows].tolist()]
        cj = [code(ids[b]) for b in pairs.j[rows].tolist()]
        bounds_l = bounds.tolist()
        higher = rule.higher_is_riskier
        best: dict[tuple[int, int], int] = {}  # (step, pair key) -> position of its riskiest
        steps, keys = [], []
        for pos, (row, a, b, value) in enumerate(zip(rows_l, ci, cj, values_l, strict=True)):
            step = bisect.bisect_right(bounds_l, row) - 1
            key = (min(a, b) << 32) | max(a, b)
            steps.append(step)
            keys.append(key)
            kept = best.get((step, key))
            if kept is None or ((value > values_l[kept]) if higher else (value < values_l[kept])):
                best[step, key] = pos
        picked = sorted(best.values())
        at = [0] * len(bounds_l)
        for pos in picked:
            at[steps[pos] + 1] += 1
        for k in range(1, len(at)):
            at[k] += at[k - 1]
        return (
            np.array([keys[pos] for pos in picked], dtype=np.int64),
            rows[picked],
            hot_values[picked],
            np.array(at, dtype=np.int64),
        )

    def _pair_keys(self, scores: PairScores, rows) -> np.ndarray:
        """The unordered pair key of each of ``rows`` (indices or a slice) of ``scores``:
        both orders of a pair give the same key."""
        frame, pairs = scores.frame, scores.pairs
        ci = self._ids.codes(frame.agent_id[pairs.i[rows]]).astype(np.int64)
        cj = self._ids.codes(frame.agent_id[pairs.j[rows]]).astype(np.int64)
        return (np.minimum(ci, cj) << 32) | np.maximum(ci, cj)

    def _undefined_keys(self, rule, scores, frame, step_rows, leaving) -> set[int]:
        """Which of the ``leaving`` pairs (keys) have, in this step (rows ``step_rows``
        of ``scores``, its agents in ``frame``), a value of ``rule`` undefined (NaN) in
        every order scored. Only the leaving pairs' rows are looked at: keying every
        row of the step cost 0.2 ms at the intersection's 818 pairs (1-D ttc is NaN off
        the following pairs) and grows with the scene."""
        lo, hi, first_agent = step_rows
        nan = np.isnan(scores.measures[rule.column][lo:hi])
        if not nan.any():
            return set()
        ids = frame.agent_id.tolist()
        pi, pj = scores.pairs.i[lo:hi], scores.pairs.j[lo:hi]
        out = set()
        for key in leaving:
            try:  # the pair's agents, as rows of scores.frame
                a = ids.index(self._ids.word(key >> 32)) + first_agent
                b = ids.index(self._ids.word(key & 0xFFFFFFFF)) + first_agent
            except ValueError:  # one of them has gone: the pair has no rows
                continue
            mine = ((pi == a) & (pj == b)) | ((pi == b) & (pj == a))
            if mine.any() and nan[mine].all():
                out.add(key)
        return out

    def _advance(self, n, keys, rows, hot_values, scores, frame, present, messages, step_rows):
        """One step of rule ``n``'s hysteresis: its hot pairs (``keys``, their ``rows``
        in ``scores`` and values) against the alerts open; messages appended. Returns
        the step's agent ids if a clear needed them (``present``, made once a step).
        ``step_rows``: the step's rows in ``scores`` and the row of its first agent.

        A step has a few hot pairs, so this works on Python lists and the open alerts'
        dict: a dozen numpy calls on arrays of a few keys cost several times more."""
        rule, active = self.rules[n], self.active[n]
        higher = rule.higher_is_riskier
        keys_l, values_l = keys.tolist(), hot_values.tolist()
        # the level in the values' own precision, as numpy compares them (float32)
        threshold = hot_values.dtype.type(rule.threshold).item()
        hot = set(keys_l)
        leaving = [k for k in active if k not in hot]
        if leaving:
            undefined = self._undefined_keys(rule, scores, frame, step_rows, leaving)
            for k in leaving:
                state = active[k]
                if k in undefined:  # scored, but its value undefined: wait and see
                    if state.undefined_since is None:
                        state.undefined_since = frame.time
                    if frame.time - state.undefined_since < UNDEFINED_GRACE_S - 1e-9:
                        continue
                    active.pop(k)
                    messages.append(self._cleared(rule, state, frame, None, k, "undefined"))
                    continue
                if present is None:
                    present = set(frame.agent_id.tolist())
                messages.append(self._cleared(rule, active.pop(k), frame, present, k))
        candidates = []
        for idx, (k, value) in enumerate(zip(keys_l, values_l, strict=True)):
            state = active.get(k)
            if state is not None:  # open and still hot
                state.undefined_since = None
                state.value = value
                if (value > state.peak) if higher else (value < state.peak):
                    state.peak = value
            elif (value >= threshold) if higher else (value <= threshold):
                candidates.append(idx)
        room = self.max_active - len(active)
        if len(candidates) > room:
            self.suppressed += len(candidates) - max(room, 0)
            picked = np.asarray(candidates, dtype=np.int64)
            riskiest = np.argsort(-hot_values[picked] if higher else hot_values[picked])
            candidates = picked[riskiest][: max(room, 0)].tolist()
        agent_id, pairs = scores.frame.agent_id, scores.pairs
        for idx in candidates:
            row, value = int(rows[idx]), values_l[idx]
            i, j = int(pairs.i[row]), int(pairs.j[row])
            state = _Active(self._next_id, frame.step, frame.time, value, value,
                            str(agent_id[i]), str(agent_id[j]))  # fmt: skip
            self._next_id += 1
            active[keys_l[idx]] = state
            self.raised += 1
            messages.append(self._raised(rule, state, frame, scores, row))
        return present

    def _base(self, event: str, rule: AlertRule, state: _Active, frame) -> dict:
        return {
            "run_id": self.run_id,
            "event": event,
            "alert_id": state.alert_id,
            "measure": rule.column,
            "rule": rule.describe(),
            "threshold": rule.threshold,
            "clear_at": rule.clear,
            "step": frame.step,
            "time": round(frame.time, 6),
            "ego_id": state.ego_id,
            "other_id": state.other_id,
        }

    def _raised(self, rule, state, frame, scores, row) -> dict:
        """``row`` of ``scores`` (whose frame holds the pair's agents), at ``frame``'s step."""
        pairs, kind = scores.pairs, scores.frame.kind
        i, j = int(pairs.i[row]), int(pairs.j[row])
        message = self._base("raised", rule, state, frame)
        message["value"] = _finite(state.value)
        message["ego_kind"] = KIND_LABELS[int(kind[i])]
        message["other_kind"] = KIND_LABELS[int(kind[j])]
        for name in ("distance",):
            if name in scores.measures:
                message[name] = _finite(float(scores.measures[name][row]))
        return message

    def _cleared(self, rule, state, frame, present, pair_key, reason: str | None = None) -> dict:
        self.cleared += 1
        if reason is None:
            lo, hi = self._ids.word(pair_key >> 32), self._ids.word(pair_key & 0xFFFFFFFF)
            reason = "below" if lo in present and hi in present else "gone"
        message = self._base("cleared", rule, state, frame)
        message.update(
            reason=reason,
            peak=_finite(state.peak),
            last_value=_finite(state.value),
            since_step=state.since_step,
            since_time=round(state.since_time, 6),
            duration_s=round(frame.time - state.since_time, 6),
        )
        return message

    def finish(self, frame) -> list[dict]:
        """Clear every alert still open when the run ends."""
        out = []
        for rule, active in zip(self.rules, self.active, strict=True):
            for k, state in list(active.items()):
                out.append(self._cleared(rule, state, frame, None, k, "run ended"))
            active.clear()
        return out


def _finite(value: float) -> float | None:
    """JSON has no NaN or infinity: they become null."""
    return value if math.isfinite(value) else None
