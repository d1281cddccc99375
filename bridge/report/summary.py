"""From what ``collect`` read to the report's numbers: thresholds, detection, lead
time, steadiness, false alarms, AUC and AP (the definitions of docs/evaluation.md).

``summarise`` returns a :class:`Summary`: ``data`` is report.json (its keys are
fixed: runs, thresholds, per_kind, overall, conventional), the other fields
are what the figures draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bridge.report.alarms import Detection, detect, join_steps, window_score
from bridge.report.collect import Collected, EventTrace
from bridge.report.measures import CONVENTIONAL, REFERENCE_MEASURE, REFERENCE_THRESHOLD_S
from bridge.report.ranking import average_precision, roc_auc, roc_curve
from risknet.measures import FORECAST_COLUMNS
from risknet.predict.dataset import DT as FORECAST_DT_S

EQUAL_FAR = "equal_far"
CONVENTIONAL_SET = "conventional"


@dataclass
class Summary:
    data: dict
    measures: list[str]
    kinds: list[str]
    thresholds: dict[str, dict[str, float]]  # set -> measure -> value in its unit
    lead_times: dict[str, dict[str, dict[str, list[float]]]]  # set -> kind -> measure -> [s]
    roc: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]  # kind -> measure -> (fpr, tpr)
    representative: dict[str, EventTrace] = field(default_factory=dict)  # kind -> event
    skipped: dict[str, int] = field(default_factory=dict)


def conventional_thresholds(
    measures: list[str], overrides: dict[str, float], equal_far: dict[str, float] | None = None
) -> dict[str, float]:
    """Set (a): the file's values, else the literature's, else the equal-FAR value
    (None in place of the latter before it is known)."""
    out = {}
    for m in measures:
        if m in overrides:
            out[m] = overrides[m]
        elif m in CONVENTIONAL:
            out[m] = CONVENTIONAL[m]
        else:
            out[m] = (equal_far or {}).get(m)
    return out


def _finite(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p25": None, "p75": None}
    p25, median, p75 = np.percentile(values, [25, 50, 75])
    return {"median": float(median), "p25": float(p25), "p75": float(p75)}


#: the forecast columns are computed on the predictor's grid (every FORECAST_DT_S), not
#: every step: their steady share counts those steps only, or a 0.1 s run would cap it
#: at about one half
FORECAST_MEASURES = frozenset(column.name for column in FORECAST_COLUMNS)


def _cadence_s(measure: str, step_length_s: float) -> float:
    if measure in FORECAST_MEASURES:
        return max(step_length_s, FORECAST_DT_S)
    return step_length_s


def _detections(traces: list[EventTrace], measure: str, threshold_score: float) -> list[Detection]:
    return [
        detect(t.time, t.step, t.risk[measure], threshold_score, t.start_time, t.conflict_time,
               _cadence_s(measure, t.step_length_s), join_steps(t.step_length_s))
        for t in traces
    ]  # fmt: skip


def _entry(found: list[Detection], pos: np.ndarray, neg: np.ndarray) -> dict:
    hits = [d for d in found if d.detected]
    return {
        "events": len(found),
        "detected": len(hits),
        "detection_rate": _finite(len(hits) / len(found)) if found else None,
        "lead_time_s": _quantiles([d.lead_time_s for d in hits]),
        "steady_share": _finite(float(np.mean([d.steady_share for d in hits]))) if hits else None,
        "episodes": _finite(float(np.mean([d.episodes for d in hits]))) if hits else None,
        "auc": _finite(roc_auc(pos, neg)),
        "ap": _finite(average_precision(pos, neg)),
    }


def representative_event(traces: list[EventTrace]) -> EventTrace:
    """The event of median minimum TTC (never closing counts as +inf)."""
    ranked = sorted(
        traces,
        key=lambda t: (math.inf if math.isnan(t.min_ttc) else t.min_ttc, t.run_id, t.event_id),
    )
    return ranked[(len(ranked) - 1) // 2]


def _threshold_sets(c: Collected, names, by_name, overrides):
    """Both threshold sets, and the control runs' alarm episodes at each threshold."""
    target = c.fixed[(REFERENCE_MEASURE, REFERENCE_THRESHOLD_S)]
    equal_far: dict[str, float] = {}
    episodes: dict[tuple[str, float], int] = dict(c.fixed)
    for m in names:
        if m == REFERENCE_MEASURE:
            equal_far[m] = REFERENCE_THRESHOLD_S
            continue
        score, n = c.histograms[m].matching_threshold(target)
        equal_far[m] = by_name[m].threshold_value(score)
        episodes[(m, equal_far[m])] = n
    sets = {
        EQUAL_FAR: equal_far,
        CONVENTIONAL_SET: conventional_thresholds(names, overrides, equal_far),
    }
    return sets, episodes


def _one_set(c: Collected, names, by_name, kinds, thresholds, episodes, positives, negatives):
    """per_kind and overall entries for one threshold set, and the lead times."""
    hours, agent_hours = c.control_hours, c.control_agent_hours
    per_kind: dict[str, dict] = {}
    overall: dict[str, dict] = {}
    leads: dict[str, dict[str, list[float]]] = {}
    for m in names:
        score = by_name[m].threshold_score(thresholds[m])
        everything = []
        for kind in kinds:
            traces = [t for t in c.traces if t.kind == kind]
            found = _detections(traces, m, score)
            everything.extend(found)
            per_kind.setdefault(kind, {})[m] = _entry(found, positives[kind][m], negatives[kind][m])
            leads.setdefault(kind, {})[m] = [d.lead_time_s for d in found if d.detected]
        pos = np.concatenate([positives[k][m] for k in kinds]) if kinds else np.empty(0)
        neg = np.concatenate([negatives[k][m] for k in kinds]) if kinds else np.empty(0)
        n = episodes[(m, thresholds[m])]
        overall[m] = {
            **_entry(everything, pos, neg),
            "false_alarms_per_h": _finite(n / hours) if hours > 0 else None,
            "false_alarms_per_h_per_100_agents": (
                _finite(100.0 * n / agent_hours) if agent_hours > 0 else None
            ),
        }
    return {"per_kind": per_kind, "overall": overall}, leads


def summarise(c: Collected, overrides: dict[str, float]) -> Summary:
    names = [m.name for m in c.measures]
    by_name = {m.name: m for m in c.measures}
    kinds = sorted({t.kind for t in c.traces})
    sets, episodes = _threshold_sets(c, names, by_name, overrides)

    # scores of the positive windows per kind, and the negative ones (threshold-free)
    def positive_scores(kind: str, m: str) -> np.ndarray:
        return np.array([window_score(t.time, t.risk[m], t.start_time, t.conflict_time)
                         for t in c.traces if t.kind == kind])  # fmt: skip

    positives = {kind: {m: positive_scores(kind, m) for m in names} for kind in kinds}
    negatives = {
        kind: {m: c.negatives.get(kind, {}).get(m, np.empty(0)) for m in names} for kind in kinds
    }
    results: dict[str, dict] = {}
    lead_times: dict[str, dict] = {}
    for set_name, thresholds in sets.items():
        results[set_name], lead_times[set_name] = _one_set(
            c, names, by_name, kinds, thresholds, episodes, positives, negatives
        )
    data = {
        "runs": {"event": c.event_runs, "control": c.control_runs},
        "thresholds": {
            CONVENTIONAL_SET: {m: _finite(v) for m, v in sets[CONVENTIONAL_SET].items()},
            EQUAL_FAR: {m: _finite(v) for m, v in sets[EQUAL_FAR].items()},
        },
        "per_kind": results[EQUAL_FAR]["per_kind"],
        "overall": results[EQUAL_FAR]["overall"],
        CONVENTIONAL_SET: results[CONVENTIONAL_SET],
    }
    roc = {
        kind: {m: roc_curve(positives[kind][m], negatives[kind][m]) for m in names}
        for kind in kinds
    }
    representative = {
        kind: representative_event([t for t in c.traces if t.kind == kind]) for kind in kinds
    }
    return Summary(
        data=data,
        measures=names,
        kinds=kinds,
        thresholds=sets,
        lead_times=lead_times,
        roc=roc,
        representative=representative,
        skipped=dict(c.skipped),
    )
