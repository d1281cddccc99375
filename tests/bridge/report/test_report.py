"""``risknet report`` on a small real campaign (two highway kinds x 3 seeds + controls),
checked against a direct pandas computation from the stored tables."""

import json
import re

import numpy as np
import pandas as pd
import pytest
from helpers import read_table, risknet

pytestmark = pytest.mark.sumo

# hard_brake fires at 5 s; cut_in at these seeds between 10 and 19 s (docs/events.md)
CAMPAIGN = """\
name = "report-test"
duration = 25
seeds = [1, 3, 5]

[[matrix]]
scenario = "highway"
events = [[], ["cut_in"], ["hard_brake"]]
"""
KINDS = ("cut_in", "hard_brake")
JSON_KEYS = {"runs", "thresholds", "per_kind", "overall", "conventional"}
ENTRY_KEYS = {"events", "detected", "detection_rate", "lead_time_s", "steady_share",
              "episodes", "auc", "ap"}  # fmt: skip


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    (tmp / "campaign.toml").write_text(CAMPAIGN)
    root = tmp / "data"
    risknet("campaign", tmp / "campaign.toml", "--workers", 2, "--out", root, "--no-progress")
    out = tmp / "report"
    proc = risknet("report", root, "--out", out, "--json")
    return root, out, json.loads(proc.stdout)


def fired_events(root) -> pd.DataFrame:
    events = read_table(root, "events").to_pandas()
    events["run"] = events["run"].astype(str)
    return events[events.status == "fired"]


def pairs_of(root) -> pd.DataFrame:
    pairs = (
        read_table(root, "pairs")
        .select(["run", "step", "time", "ego_id", "other_id", "ttc_2d", "field"])
        .to_pandas()
    )
    for col in ("run", "ego_id", "other_id"):
        pairs[col] = pairs[col].astype(str)
    return pairs


def test_the_report_files(evaluation):
    root, out, data = evaluation
    assert set(data) == JSON_KEYS
    assert json.loads((out / "report.json").read_text()) == data
    assert data["runs"] == {"event": 6, "control": 3}
    assert set(data["per_kind"]) == set(KINDS)
    for kind in KINDS:
        for entry in data["per_kind"][kind].values():
            assert set(entry) == ENTRY_KEYS
            assert entry["events"] == 3  # every event fired
    assert set(data["overall"]["field"]) == ENTRY_KEYS | {
        "false_alarms_per_h", "false_alarms_per_h_per_100_agents"
    }  # fmt: skip
    assert set(data["conventional"]) == {"per_kind", "overall"}
    assert data["thresholds"]["equal_far"]["ttc_2d"] == 3.0
    # no convention for the field: set (a) takes its equal-FAR threshold
    assert data["thresholds"]["conventional"]["field"] == data["thresholds"]["equal_far"]["field"]
    # report.md embeds every figure, and every figure it names is there
    text = (out / "report.md").read_text()
    linked = set(re.findall(r"!\[[^\]]*\]\((figures/[^)]+\.png)\)", text))
    on_disk = {f"figures/{p.name}" for p in (out / "figures").glob("*.png")}
    assert linked == on_disk
    assert {f"figures/event_{k}.png" for k in KINDS} | {
        "figures/roc.png", "figures/lead_times.png", "figures/false_alarms.png",
        "figures/field_heatmap.png", "figures/conflicts.png",
    } <= on_disk  # fmt: skip


def test_detection_and_lead_time_equal_a_direct_computation(evaluation):
    """ttc_2d <= 3 s (in both threshold sets) computed here with pandas from the pairs
    and events tables: an alarm step of the actor-target pair in [start - 1 s, conflict]."""
    root, _, data = evaluation
    pairs = pairs_of(root)
    events = fired_events(root)
    for kind in KINDS:
        leads = []
        for ev in events[events.kind == kind].itertuples():
            ids = {ev.actor, ev.target}
            mine = pairs[(pairs.run == ev.run) & pairs.ego_id.isin(ids) & pairs.other_id.isin(ids)]
            inside = mine.time.between(ev.start_time - 1.0 - 1e-6, ev.conflict_time + 1e-6)
            alarm = mine[inside & (mine.ttc_2d <= 3.0)]
            if len(alarm):
                leads.append(ev.conflict_time - alarm.time.min())
        assert leads, f"no {kind} event detected by ttc_2d <= 3 s"
        for report in (data["per_kind"], data["conventional"]["per_kind"]):
            got = report[kind]["ttc_2d"]
            assert got["detected"] == len(leads)
            p25, median, p75 = np.percentile(leads, [25, 50, 75])
            assert got["lead_time_s"] == pytest.approx({"median": median, "p25": p25, "p75": p75})


def control_episodes(root, alarm_of) -> tuple[int, float]:
    """Alarm episodes on all pairs of the control runs, with pandas; and their hours."""
    runs = pd.read_parquet(root / "runs.parquet")
    controls = runs[runs.events == "[]"]
    pairs = pairs_of(root)
    pairs = pairs[pairs.run.isin(set(controls.run_id))]
    alarm = pairs[alarm_of(pairs)].copy()
    alarm["a"] = alarm[["ego_id", "other_id"]].min(axis=1)
    alarm["b"] = alarm[["ego_id", "other_id"]].max(axis=1)
    steps = alarm.drop_duplicates(["run", "a", "b", "step"]).sort_values(["run", "a", "b", "step"])
    same = (steps[["run", "a", "b"]] == steps[["run", "a", "b"]].shift()).all(axis=1)
    new = ~same | (steps.step.diff() > 10)  # 0.1 s steps: 10 steps apart still join
    return int(new.sum()), controls.sim_time_s.sum() / 3600.0


def test_false_alarms_equal_a_direct_computation(evaluation):
    """ttc_2d <= 3 s, and the field at its equal-FAR threshold (the histogram's count
    at a bin edge), counted directly on the control runs."""
    root, _, data = evaluation
    episodes, hours = control_episodes(root, lambda p: p.ttc_2d <= 3.0)
    assert episodes > 0
    assert data["overall"]["ttc_2d"]["false_alarms_per_h"] == pytest.approx(episodes / hours)
    field = data["thresholds"]["equal_far"]["field"]
    episodes, hours = control_episodes(root, lambda p: p.field >= field)
    assert data["overall"]["field"]["false_alarms_per_h"] == pytest.approx(episodes / hours)


def test_encounters_carry_a_conflict_type(evaluation):
    root, _, _ = evaluation
    encounters = read_table(root, "encounters").to_pandas()
    types = encounters.conflict_type.dropna()
    assert len(types) > 0.99 * len(encounters)
    assert set(types) <= {"rear-end", "lane-change", "crossing"}
    assert "rear-end" in set(types)  # a highway: followers and leaders
