"""report.md: the report's tables and figures as one Markdown page that reads on its own."""

from __future__ import annotations

import pandas as pd

from bridge.report.collect import CONFLICT_TTC_S
from bridge.report.measures import BELOW_ZERO, REFERENCE_MEASURE, REFERENCE_THRESHOLD_S
from bridge.report.summary import CONVENTIONAL_SET, EQUAL_FAR, Summary
from bridge.store.encounters import CONFLICT_TYPES

DEFINITIONS = f"""\
Definitions (fixed; risknet's docs/evaluation.md has them in full):

- **alarm**: a pair's value at a step on the dangerous side of the measure's
  threshold (its registered direction); a pair is unordered, its value at a
  step the more dangerous of its two ordered rows. An **episode** is a maximal
  run of alarm steps, joined across gaps under 1 s.
- **detected**: the actor-target pair has an alarm step in
  [start - 1 s, conflict]; **lead time** = conflict - the first such step.
- **steady share** / **episodes**: over [first alarm, conflict], the share of
  steps in alarm (the forecast measures': their 0.2 s steps) and the number of
  episodes (means over detected events).
- **false alarms per hour**: episodes on all pairs of the control runs per
  simulated hour (per 100 agents: per 100 agent-hours).
- **thresholds**: (a) conventional: ttc, ttc_2d <= 3 s, thw <= 1 s,
  drac >= 3 m/s^2, rss: both RSS margins < 0; every other measure the
  equal-FAR value. (b) equal false-alarm rate: each measure's threshold gives
  the false-alarm rate of {REFERENCE_MEASURE} <= {REFERENCE_THRESHOLD_S:g} s on the
  control runs. (b) is the fair comparison.
- **AUC / AP**: positive windows = each event's actor-target pair over
  [start, conflict]; negative windows = the pairs of that kind's control runs
  cut into windows as long as the kind's median positive window; a window's
  score is its most dangerous value.
"""


THRESHOLD_HEADER = ["measure", "unit", "dangerous", "(a) conventional", "false alarms / h (a)",
                    "(b) equal FAR", "false alarms / h (b)"]  # fmt: skip


def _num(x, digits: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and abs(x) >= 1e4:
        return f"{x:,.0f}"
    return f"{x:.{digits}f}"


def _threshold(measure: str, value) -> str:
    if value is None:
        return "-"
    if measure == "rss" and value == BELOW_ZERO:
        return "< 0"
    if abs(value) > 1e30:
        return "never (above every control value)"
    return f"{value:.4g}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _best(per_measure: dict) -> str:
    ranked = sorted(
        per_measure.items(),
        key=lambda kv: (kv[1]["detected"], kv[1]["lead_time_s"]["median"] or -1.0),
        reverse=True,
    )
    return ranked[0][0] if ranked and ranked[0][1]["detected"] else "-"


def _detected_lead(e: dict) -> str:
    lead = e["lead_time_s"]["median"]
    return f"{e['detected']}/{e['events']}" + ("" if lead is None else f", {lead:.1f} s")


def headline_table(per_kind: dict, measures: list[str]) -> str:
    """Per kind: detected/events and the median lead time [s] of every measure."""
    rows = []
    for kind, per_measure in per_kind.items():
        events = next(iter(per_measure.values()))["events"]
        cells = [_detected_lead(per_measure[m]) for m in measures]
        rows.append([kind, str(events), *cells, _best(per_measure)])
    return _table(["event kind", "events", *measures, "first to warn"], rows)


def detail_table(per_measure: dict, measures: list[str], false_alarms: bool = False) -> str:
    header = ["measure", "detected", "rate", "lead median [p25, p75] s", "steady share",
              "episodes", "AUC", "AP"]  # fmt: skip
    if false_alarms:
        header += ["false alarms / h", "/ h / 100 agents"]
    rows = []
    for m in measures:
        e = per_measure[m]
        lead = e["lead_time_s"]
        row = [
            m, f"{e['detected']}/{e['events']}", _num(e["detection_rate"]),
            f"{_num(lead['median'], 1)} [{_num(lead['p25'], 1)}, {_num(lead['p75'], 1)}]",
            _num(e["steady_share"]), _num(e["episodes"], 1), _num(e["auc"]), _num(e["ap"]),
        ]  # fmt: skip
        if false_alarms:
            row += [_num(e["false_alarms_per_h"], 1), _num(e["false_alarms_per_h_per_100_agents"])]
        rows.append(row)
    return _table(header, rows)


def conflict_table(conflicts: pd.DataFrame) -> str:
    if conflicts.empty:
        return "No encounter reached a minimum 2-D TTC of 1.5 s."
    frame = conflicts.assign(conflict_type=conflicts.conflict_type.fillna("unknown"))
    counts = frame.groupby(["scenario", "runs", "conflict_type"]).size().unstack(fill_value=0)
    types = [t for t in (*CONFLICT_TYPES, "unknown") if t in counts.columns]
    rows = []
    for (scenario, runs), row in counts.iterrows():
        cells = [str(int(row.get(t, 0))) for t in types]
        sub = frame[(frame.scenario == scenario) & (frame.runs == runs)]
        rows.append([
            scenario, runs, *cells, str(len(sub)),
            _num(pd.to_numeric(sub.min_ttc_2d).median()),
            _num(pd.to_numeric(sub.pet).median()),
        ])  # fmt: skip
    return _table(["family", "runs", *types, "total", "median min 2-D TTC s", "median PET s"], rows)


def render(
    s: Summary, conflicts: pd.DataFrame, figures: dict[str, str], about: dict[str, str]
) -> str:
    """The whole page; ``figures`` maps a name to its path relative to report.md."""
    data = s.data
    overall_b = data["overall"]
    overall_a = data[CONVENTIONAL_SET]["overall"]
    skipped = sum(s.skipped.values())
    fired = next(iter(overall_b.values()))["events"] if overall_b else 0
    out = [
        "# Risk measures on injected events",
        "",
        f"Dataset `{about['root']}`: {data['runs']['event']} event runs ({fired} fired events, "
        f"{skipped} skipped), {data['runs']['control']} control runs "
        f"({about['control_hours']} simulated hours). Written {about['when']} by risknet "
        f"{about['version']} (`{about['command']}`).",
        "",
        DEFINITIONS,
        "## Thresholds",
        "",
        _table(
            THRESHOLD_HEADER,
            [
                [
                    m,
                    about["units"][m],
                    about["directions"][m],
                    _threshold(m, s.thresholds[CONVENTIONAL_SET][m]),
                    _num(overall_a[m]["false_alarms_per_h"], 1),
                    _threshold(m, s.thresholds[EQUAL_FAR][m]),
                    _num(overall_b[m]["false_alarms_per_h"], 1),
                ]
                for m in s.measures
            ],
        ),
        "",
        "## Who warns first at an equal false-alarm rate (set b)",
        "",
        "Each cell: events detected / events, median lead time.",
        "",
        headline_table(data["per_kind"], s.measures),
        "",
        "### All kinds together (set b)",
        "",
        detail_table(overall_b, s.measures, false_alarms=True),
        "",
    ]
    for kind in s.kinds:
        out += [f"### {kind} (set b)", "", detail_table(data["per_kind"][kind], s.measures), ""]
        if f"event_{kind}" in figures:
            out += [f"![{kind}: a representative event]({figures[f'event_{kind}']})", ""]
    out += [
        "## At the conventional thresholds (set a)",
        "",
        headline_table(data[CONVENTIONAL_SET]["per_kind"], s.measures),
        "",
        detail_table(overall_a, s.measures, false_alarms=True),
        "",
    ]
    return "\n".join(out + _figures_and_conflicts(conflicts, figures))


def _figures_and_conflicts(conflicts: pd.DataFrame, figures: dict[str, str]) -> list[str]:
    out = ["## Figures", ""]
    captions = {
        "roc": "ROC curves per event kind (AUC in the legend)",
        "lead_times": "Lead times of the detected events at an equal false-alarm rate",
        "false_alarms": "False alarms per simulated hour on the control runs",
        "field_heatmap": "Where the field concentrates in one control run",
    }
    for name, caption in captions.items():
        if name in figures:
            out += [f"**{caption}**", "", f"![{caption}]({figures[name]})", ""]
    out += [
        f"## Conflicts (SSAM-style: encounters with a minimum 2-D TTC <= {CONFLICT_TTC_S:g} s)",
        "",
        "Conflict type from the angle between the two headings at the encounter's most "
        "critical step, with FHWA SSAM's limits: rear-end below 30 deg, crossing above "
        "85 deg, lane-change between.",
        "",
        conflict_table(conflicts),
        "",
    ]
    if "conflicts" in figures:
        out += [f"![conflict histograms]({figures['conflicts']})", ""]
    return out
