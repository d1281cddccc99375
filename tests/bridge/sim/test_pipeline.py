"""Real SUMO runs through the whole pipeline: scenario -> libsumo -> field -> Parquet."""

import json
import signal

import duckdb
import numpy as np
import pandas as pd
import polars as pl
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from helpers import kill_run_when, read_table, risknet, sorted_table

pytestmark = pytest.mark.sumo

EXPECTED_KINDS = {
    "highway": {"car", "truck"},
    "intersection": {"car", "pedestrian", "bicycle"},
    "roundabout": {"car"},
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One 30 s run of each family into one dataset root."""
    root = tmp_path_factory.mktemp("dataset")
    for family in EXPECTED_KINDS:
        risknet("run", family, "--duration", 30, "--seed", 3, "--out", root, "--no-progress")
    return root


@pytest.mark.parametrize("family", sorted(EXPECTED_KINDS))
def test_each_family_produces_scored_agents(dataset, family):
    agents = read_table(dataset, "agents").filter(pc.field("scenario") == family)
    pairs = read_table(dataset, "pairs").filter(pc.field("scenario") == family)
    kinds = set(agents.column("kind").to_pylist())
    assert EXPECTED_KINDS[family] <= kinds, kinds
    assert agents.num_rows > 0 and pairs.num_rows > 0
    field = pairs.column("field").to_numpy()
    assert np.all(np.isfinite(field)) and field.max() > 0
    assert pairs.column("time").to_numpy().max() == pytest.approx(30.0)
    # Pairs reference agents present at the same step.
    steps = agents.column("step").to_numpy()
    assert set(pairs.column("step").to_numpy()) <= set(steps)
    # Agents sit on the network, with real sizes and headings.
    assert np.all(agents.column("length").to_numpy() > 0)
    heading = agents.column("heading").to_numpy()
    assert np.all(np.abs(heading) <= np.pi + 1e-9)


def test_runs_table_matches_the_data(dataset):
    runs = pq.read_table(dataset / "runs.parquet").to_pylist()
    assert sorted(r["scenario"] for r in runs) == sorted(EXPECTED_KINDS)
    agents = read_table(dataset, "agents")
    pairs = read_table(dataset, "pairs")
    for run in runs:
        assert run["status"] == "completed" and run["error"] is None
        assert run["steps"] == 300 and run["sim_time_s"] == pytest.approx(30.0)
        mine = pc.field("run") == run["run_id"]
        assert agents.filter(mine).num_rows == run["agent_steps"]
        assert pairs.filter(mine).num_rows == run["pairs_scored"]
        assert json.loads(run["params"])  # resolved scenario parameters are recorded
        kinds = json.loads(run["agents_by_kind"])
        assert EXPECTED_KINDS[run["scenario"]] <= set(kinds)


def test_encounters_table(dataset):
    encounters = read_table(dataset, "encounters").to_pandas()
    runs = pq.read_table(dataset / "runs.parquet").to_pylist()
    assert len(encounters) == sum(r["encounters"] for r in runs) > 0
    assert set(encounters.scenario.astype(str)) == set(EXPECTED_KINDS)
    assert (encounters.end_time >= encounters.start_time).all()
    assert (encounters.agent_a.astype(str) < encounters.agent_b.astype(str)).all()
    pet = encounters.pet.dropna()
    assert len(pet) > 0 and pet.between(0.0, 10.0).all()
    # The encounter's extremes come from its pairs rows.
    assert encounters.max_field.max() == pytest.approx(
        read_table(dataset, "pairs").column("field").to_numpy().max()
    )


def test_encounters_equal_the_reference_recomputation(dataset, tmp_path):
    """The run-time path (grouping while stepping, compiled PET) writes the table the
    reference path (grouping the stored pairs, KD-tree PET) computes afterwards."""
    import shutil

    from bridge.store.encounters import write_encounters

    runs = pq.read_table(dataset / "runs.parquet").to_pylist()
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    for run in runs:
        shutil.rmtree(copy / "encounters" / f"scenario={run['scenario']}" / f"run={run['run_id']}")
        write_encounters(copy, run["scenario"], run["run_id"], run["step_length_s"])
    columns = ["scenario", "run", "encounter_id"]
    live = read_table(dataset, "encounters").to_pandas().sort_values(columns)
    again = read_table(copy, "encounters").to_pandas().sort_values(columns)
    assert len(live) > 100 and live["pet"].notna().sum() > 10
    pd.testing.assert_frame_equal(live.reset_index(drop=True), again.reset_index(drop=True))


def test_other_readers_agree(dataset):
    """DuckDB and polars read the same dataset with hive partitioning."""
    arrow_rows = read_table(dataset, "pairs").num_rows
    glob = str(dataset / "pairs" / "**" / "*.parquet")
    n_duck = duckdb.connect().execute(
        f"select count(*) from read_parquet('{glob}', hive_partitioning=true)"
    )
    assert n_duck.fetchone()[0] == arrow_rows
    n_polars = pl.scan_parquet(glob, hive_partitioning=True).select(pl.len()).collect().item()
    assert n_polars == arrow_rows


def _sorted_pairs(root):
    return sorted_table(root, "pairs", ["step", "ego_id", "other_id"])


def test_same_seed_same_pairs(tmp_path):
    for name in ("a", "b"):
        risknet(
            "run",
            "intersection",
            "--duration",
            20,
            "--seed",
            7,
            "--out",
            tmp_path / name,
            "--no-progress",
        )
    a, b = _sorted_pairs(tmp_path / "a"), _sorted_pairs(tmp_path / "b")
    assert len(a) > 1000
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    risknet(
        "run",
        "intersection",
        "--duration",
        20,
        "--seed",
        8,
        "--out",
        tmp_path / "c",
        "--no-progress",
    )
    c = _sorted_pairs(tmp_path / "c")
    assert not (len(c) == len(a) and c.equals(a))


def test_sigkill_leaves_a_readable_dataset(tmp_path):
    root = tmp_path / "killed"
    parts = root / "pairs" / "scenario=highway"
    kill_run_when(
        ["run", "highway", "--duration", 600, "--out", root, "--no-progress",
         "--flush-steps", 10],
        lambda: len(list(parts.glob("run=*/part-*.parquet"))) >= 2, "finished part files",
    )  # fmt: skip
    for table in ("agents", "pairs"):
        data = read_table(root, table)
        assert data.num_rows > 0
        glob = str(root / table / "**" / "*.parquet")
        assert (
            duckdb.connect().execute(f"select count(*) from read_parquet('{glob}')").fetchone()[0]
            == data.num_rows
        )
    runs = pq.read_table(root / "runs.parquet").to_pylist()
    assert [r["status"] for r in runs] == ["running"]  # the row says it did not complete
    assert runs[0]["finished_at"] is None


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stopped_run_records_itself_interrupted_and_keeps_every_step(tmp_path, how):
    """SIGTERM is what timeout, docker stop and batch schedulers send: the run stops as on
    Ctrl-C, every step it scored is written and its row says so (it stayed 'running',
    with its last steps and its end-of-run tables lost)."""
    root = tmp_path / "stopped"
    parts = root / "pairs" / "scenario=highway"
    code = kill_run_when(
        ["run", "highway", "--duration", 600, "--out", root, "--no-progress",
         "--flush-steps", 10, "--no-zenoh"],
        lambda: len(list(parts.glob("run=*/part-*.parquet"))) >= 1, "a finished part file",
        how=how,
    )  # fmt: skip
    assert code == 130
    (row,) = pq.read_table(root / "runs.parquet").to_pylist()
    assert row["status"] == "interrupted" and row["finished_at"]
    # SUMO's clock may be one step ahead: the step in flight when the signal came
    assert row["steps"] > 0
    assert row["steps"] * 0.1 - 1e-6 <= row["sim_time_s"] <= (row["steps"] + 1) * 0.1 + 1e-6
    assert read_table(root, "agents").num_rows == row["agent_steps"]
    assert read_table(root, "pairs").num_rows == row["pairs_scored"]
    for table in ("events", "collisions"):
        assert (root / table).is_dir(), table
    assert not (root / "encounters").exists()  # written for completed runs only


def test_sumo_args_reach_sumo(tmp_path):
    fcd = tmp_path / "fcd.xml"
    risknet(
        "run",
        "roundabout",
        "--duration",
        5,
        "--out",
        tmp_path / "d",
        "--no-progress",
        "--sumo-args",
        f"--fcd-output {fcd}",
    )
    assert fcd.exists() and "<timestep" in fcd.read_text()


def test_pairs_table_has_every_registered_measure(dataset):
    from risknet.measures import COLUMNS

    names = set(read_table(dataset, "pairs").schema.names)
    assert set(COLUMNS) <= names


def test_lane_ttc_agrees_with_2d_ttc_on_a_straight_lane(dataset):
    """For followers and leaders driving straight in one lane, 1-D and 2-D TTC agree."""
    pairs = read_table(dataset, "pairs").filter(pc.field("scenario") == "highway").to_pandas()
    agents = read_table(dataset, "agents").filter(pc.field("scenario") == "highway")
    agents = agents.select(["step", "agent_id", "lane", "heading"]).to_pandas()
    for frame in (pairs, agents):
        for col in frame.columns:
            if str(frame[col].dtype) == "category":
                frame[col] = frame[col].astype(str)
    merged = pairs.merge(
        agents.rename(columns={"agent_id": "ego_id", "lane": "ego_lane", "heading": "ego_h"}),
        on=["step", "ego_id"],
    ).merge(
        agents.rename(columns={"agent_id": "other_id", "lane": "other_lane", "heading": "other_h"}),
        on=["step", "other_id"],
    )
    # Both on the same lane of the straight motorway, neither changing lanes
    # (headings equal within 1 mrad), closing within 20 s (beyond that a
    # 1 mrad heading difference drifts the boxes apart laterally in 2-D).
    straight = merged[
        np.isfinite(merged.ttc)
        & (merged.ttc < 20.0)
        & (merged.ego_lane == merged.other_lane)
        & (np.abs(merged.ego_h - merged.other_h) < 1e-3)
    ]
    assert len(straight) >= 10
    relative = np.abs(straight.ttc_2d - straight.ttc) / straight.ttc
    assert relative.max() < 0.05
