"""Bad input to ``risknet report``: one line on stderr, exit code 2, nothing written."""

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from helpers import risknet

from bridge.store.runs import RunRecord, upsert_run


def tiny_dataset(root, runs, **record):
    """runs.parquet with ``runs`` = [(run_id, events JSON)] or [(run_id, events JSON,
    {RunRecord field: value})], and an empty pairs/ folder."""
    for run_id, events, *extra in runs:
        fields = {"duration_s": 10.0, "step_length_s": 0.1, **record, **(extra[0] if extra else {})}
        upsert_run(root, RunRecord(
            run_id=run_id, scenario="highway", params="{}", seed=1, events=events,
            status="completed", started_at="", **fields,
        ))  # fmt: skip
    part = root / "pairs" / "scenario=highway" / f"run={runs[0][0]}"
    part.mkdir(parents=True)
    empty = {"step": pa.int32(), "time": pa.float64(), "ego_id": pa.string(),
             "other_id": pa.string(), "field": pa.float32(), "ttc_2d": pa.float32()}  # fmt: skip
    columns = {name: pa.array([], kind) for name, kind in empty.items()}
    pq.write_table(pa.table(columns), part / "part-00000.parquet")
    return root


EVENT = json.dumps([{"event_id": "e0", "kind": "cut_in", "params": {}}])


@pytest.fixture
def dataset(tmp_path):
    return tiny_dataset(tmp_path / "data", [("with-event", EVENT), ("control", "[]")])


def refused(*args) -> str:
    proc = risknet("report", *args, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("risknet: error: "), proc.stderr
    return lines[0]


def test_a_folder_that_is_not_a_dataset(tmp_path):
    assert "not a risknet dataset" in refused(tmp_path)
    assert "no such folder" in refused(tmp_path / "missing")


def test_a_dataset_without_controls_or_without_events(tmp_path):
    events_only = tiny_dataset(tmp_path / "a", [("with-event", EVENT)])
    assert "no control runs" in refused(events_only)
    controls_only = tiny_dataset(tmp_path / "b", [("control", "[]")])
    assert "no completed runs with events" in refused(controls_only)


def test_a_control_scored_otherwise_is_no_control(tmp_path):
    """A control run without the event run's forecast has no risk_forecast at all (its
    threshold would fall below every value); one with other engine parameters or another
    step length scores other measures. None of them is matched."""
    for n, other in enumerate(
        [
            {"forecast": ""},
            {"forecast": "cv", "engine_config": '{"field": {"k": 2.0}}'},
            {"forecast": "cv", "step_length_s": 0.2},
            {"forecast": "cv", "sumo_args": "--lateral-resolution 0.8"},
        ]
    ):
        runs = [("with-event", EVENT, {"forecast": "cv"}), ("control", "[]", other)]
        root = tiny_dataset(tmp_path / f"d{n}", runs)
        assert "no control runs" in refused(root)
        assert "scored alike" in refused(root)


def test_a_run_whose_pairs_rows_are_missing_is_refused(tmp_path):
    """runs.parquet says the control scored 5 pairs; pairs/ holds none of them (a part file
    deleted): its hours would count as hours without false alarms."""
    root = tiny_dataset(
        tmp_path / "d", [("with-event", EVENT, {"pairs_scored": 0}), ("control", "[]")],
        pairs_scored=5,
    )  # fmt: skip
    line = refused(root, "--measures", "field", "--out", tmp_path / "report", "--no-progress")
    assert "run control: pairs/ holds 0 of the 5 rows runs.parquet says it scored" in line
    assert not (tmp_path / "report").exists()


def test_an_unknown_measure(dataset):
    assert "unknown measure 'fieldd'" in refused(dataset, "--measures", "field,fieldd")
    assert not (dataset / "report").exists()
    assert "'alpha_lon' has no direction" in refused(dataset, "--measures", "alpha_lon")


@pytest.mark.parametrize(
    "text, message",
    [
        ("ttc = [3", "not valid TOML"),
        ('ttc = "3 s"', "ttc must be a number"),
        ("ttc_3d = 3.0", "'ttc_3d' is not a measure of this report"),
        ("ttc = true", "ttc must be a number"),
        ("ttc = inf", "ttc must be finite"),
    ],
)
def test_a_malformed_thresholds_file(dataset, tmp_path, text, message):
    path = tmp_path / "thresholds.toml"
    path.write_text(text + "\n")
    assert message in refused(dataset, "--thresholds", path)


def test_a_missing_thresholds_file(dataset, tmp_path):
    assert "No such file" in refused(dataset, "--thresholds", tmp_path / "missing.toml")


def test_a_fired_event_never_measured_is_skipped_and_nothing_is_written(dataset):
    """Its actor left at once: no conflict time, so no window to score (it was a
    traceback from round(nan)); with no other event the report is refused, and the
    report folder is not made."""
    part = dataset / "events" / "scenario=highway" / "run=with-event"
    part.mkdir(parents=True)
    row = {"event_id": "e0", "event_index": 0, "kind": "cut_in", "status": "fired",
           "start_time": 3.0, "conflict_time": None, "end_time": 3.1, "actor": "a",
           "target": "b", "min_ttc": None}  # fmt: skip
    types = {"event_index": pa.int32(), "start_time": pa.float64(), "conflict_time": pa.float64(),
             "end_time": pa.float64(), "min_ttc": pa.float64()}  # fmt: skip
    schema = pa.schema([(k, types.get(k, pa.string())) for k in row])
    pq.write_table(pa.Table.from_pylist([row], schema=schema), part / "part-00000.parquet")
    pairs = pa.schema([("step", pa.int32()), ("time", pa.float64()), ("ego_id", pa.string()),
                       ("other_id", pa.string()), ("field", pa.float32()),
                       ("ttc_2d", pa.float32())])  # fmt: skip
    stored = dataset / "pairs" / "scenario=highway" / "run=with-event" / "part-00000.parquet"
    pq.write_table(pairs.empty_table(), stored)
    message = refused(dataset, "--measures", "field", "--no-progress")
    assert "no event fired in its 1 event runs (1 skipped)" in message
    assert not (dataset / "report").exists()


def test_a_report_inside_a_table_or_a_stray_file_in_one(dataset):
    """--out inside pairs/ would put report files where every reader takes them for part
    files; a file that is not Parquet in a table (put there by hand) is one line."""
    # encounters/ does not exist yet: the next run would write its partitions beside it
    for inside in (dataset / "pairs", dataset / "pairs" / "scenario=highway" / "r",
                   dataset / "encounters"):  # fmt: skip
        line = refused(dataset, "--measures", "field", "--out", inside)
        assert f"inside the dataset's table {inside.relative_to(dataset).parts[0]}/" in line
    assert sorted(p.name for p in (dataset / "pairs").iterdir()) == ["scenario=highway"]
    (dataset / "pairs" / "notes.txt").write_text("not a part file\n")
    line = refused(dataset, "--measures", "field", "--no-progress")
    assert "cannot read it" in line and "notes.txt" in line
