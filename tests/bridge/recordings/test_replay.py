"""Replaying recordings in the published layouts: conversion, leaders, the dataset written,
the comparison with highD's own measures, and the refusals of bad input."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from helpers import read_table, risknet
from synthetic import highd_vehicles, write_highd, write_ind

from bridge.cli import build_parser
from bridge.cli.common import UserError
from bridge.recordings.compare import compare_highd
from bridge.recordings.drone import read_drone
from bridge.recordings.errors import RecordingError
from bridge.recordings.highd import read_highd
from bridge.recordings.recording import frames


def test_highd_rows_become_centred_frames_with_y_up_and_the_recorded_leader(tmp_path):
    write_highd(tmp_path, highd_vehicles(n_frames=5, count=2))
    rec, own = read_highd(tmp_path)
    first = next(frames(rec))
    # vehicle 1: a 12 m truck, rear at x=10 at frame 1; vehicle 2: a car 30 m ahead
    i = list(first.agent_id).index("1")
    assert first.step == 1 and first.time == pytest.approx(1 / 25)
    assert first.x[i] == pytest.approx(10.0 + 6.0)
    assert first.y[i] == pytest.approx(-15.0)  # centre 15 m down the image -> y = -15
    assert first.heading[i] == pytest.approx(0.0) and first.speed[i] == pytest.approx(30.0)
    assert first.leader_id[i] == "2"
    # dhw = 30 m rear to rear, minus the follower's 12 m = an 18 m bumper gap
    assert first.leader_gap[i] == pytest.approx(18.0)
    assert own["dhw"][0] == pytest.approx(30.0)


def test_a_highd_vehicle_driving_left_straight_heads_pi_not_minus_pi():
    """Direction 1 drives -x; its lateral speed of 0 flipped to y up must stay +0.0, or
    arctan2 gives -pi (outside the (-pi, pi] every other reader keeps)."""
    from bridge.recordings.highd import _NUMERIC_TRACKS, _convert

    tracks = pd.DataFrame({name: [0.0, 0.0] for name in _NUMERIC_TRACKS})
    tracks["id"], tracks["frame"] = [1, 1], [1, 2]
    tracks["width"], tracks["height"] = 4.5, 1.8
    tracks["xVelocity"], tracks["yVelocity"] = [-30.0, 0.0], [0.0, 0.0]  # moving, standing
    tracks["precedingId"] = 0
    out = _convert(tracks, np.zeros(2, np.int8), np.array([1, 1]))
    assert out["heading"].tolist() == [np.pi, np.pi]
    assert not np.signbit(out["vy"]).any()


def test_replay_writes_the_dataset_and_the_engine_scores_the_pair(tmp_path):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=25, count=2), recording=7)
    out = tmp_path / "out"
    result = risknet("replay", str(tmp_path / "rec"), "--format", "highd", "--out", str(out),
                     "--no-zenoh", "--no-progress", "--compare")  # fmt: skip
    runs = pq.read_table(out / "runs.parquet").to_pylist()
    assert [(r["scenario"], r["seed"], r["status"], r["steps"]) for r in runs] == [
        ("replay-highd", 7, "completed", 25)
    ]
    pairs = read_table(out, "pairs").to_pandas()
    one = pairs[(pairs.step == 1) & (pairs.ego_id.astype(str) == "1")].iloc[0]
    # 18 m gap, 30 vs 28 m/s: TTC 18 / 2 = 9 s, THW 18 / 30 = 0.6 s
    assert one.ttc == pytest.approx(9.0, rel=1e-6)
    assert one.thw == pytest.approx(0.6, rel=1e-6)
    assert (out / "encounters").is_dir() and (out / "agents").is_dir()
    comparison = json.loads(result.stdout[result.stdout.index("\n{\n") :])
    assert comparison["pairs"] == 25
    assert comparison["dhw_reading_fits"]["same corner (upper-left x)"] == 1.0
    # highD's thw is dhw / v: ours is shorter by the follower's 12 m over 30 m/s
    assert comparison["thw_ours_minus_highd_s"]["median_abs"] == pytest.approx(0.4, rel=1e-5)
    assert comparison["thw_ours_minus_highd_same_gap_s"]["max_abs"] < 1e-6
    # highD's ttc is dhw / closing speed: ours is shorter by 12 m over 2 m/s
    assert comparison["ttc_ours_minus_highd_s"]["median_abs"] == pytest.approx(6.0, rel=1e-5)
    assert comparison["ttc_ours_minus_highd_same_gap_s"]["max_abs"] < 1e-5


def test_compare_counts_only_pairs_the_recording_names(tmp_path):
    write_highd(tmp_path, highd_vehicles(n_frames=10, count=3))
    rec, own = read_highd(tmp_path)
    from bridge.recordings.replay import ReplaySpec, replay

    record = replay(ReplaySpec(recording=rec, out=tmp_path / "out", run_id="r"))
    result = compare_highd(rec, own, tmp_path / "out", "replay-highd", record.run_id)
    assert result["pairs"] == 2 * 10  # two follower/leader pairs per frame


def test_a_window_sets_the_run_row_duration_steps_and_agents(tmp_path):
    write_highd(tmp_path, highd_vehicles(n_frames=50, count=2))  # frames 1-50: 0.04-2 s
    rec, _ = read_highd(tmp_path)
    from bridge.recordings.replay import ReplaySpec, replay

    spec = ReplaySpec(rec, tmp_path / "out", "r", start_s=0.4, end_s=1.0, step_length=0.2)
    record = replay(spec)
    # frames 10, 15, 20, 25 (every 5th, 0.4 s to 1.0 s): the window is 0.6 s long
    assert record.steps == 4 and record.sim_time_s == pytest.approx(1.0)
    assert record.duration_s == pytest.approx(0.6)
    assert record.agents == 2 and json.loads(record.agents_by_kind) == {"car": 1, "truck": 1}


def test_ind_headings_in_degrees_sizes_for_pedestrians_and_corridor_leaders(tmp_path):
    write_ind(tmp_path, n_frames=3)
    rec = read_drone(tmp_path, "ind")
    first = next(frames(rec))
    assert first.step == 0 and first.time == 0.0
    ids = list(first.agent_id)
    car0, car1, ped = ids.index("0"), ids.index("1"), ids.index("2")
    assert first.heading[car0] == pytest.approx(np.pi / 2)
    assert (first.length[ped], first.width[ped]) == (0.5, 0.5)  # published as 0 x 0
    assert first.leader_id[car0] == "1" and first.leader_id[car1] == ""
    assert first.leader_gap[car0] == pytest.approx(20.0 - 4.5)
    assert first.leader_id[ped] == ""
    first.validate()


def test_step_length_and_window_select_frames(tmp_path):
    write_highd(tmp_path, highd_vehicles(n_frames=50, count=2))
    rec, _ = read_highd(tmp_path)
    steps = [f.step for f in frames(rec, start_s=0.5, end_s=1.5, step_length=0.2)]
    assert steps == [15, 20, 25, 30, 35]


def _break(path, old: str, new: str) -> None:
    path.write_text(path.read_text().replace(old, new, 1))


BAD_INPUTS = {
    "no files": (lambda d: (d / "data" / "01_tracks.csv").unlink(), "01_tracks.csv: missing"),
    "misnamed column": (
        lambda d: _break(d / "data" / "01_tracks.csv", "xVelocity", "xVel"),
        "01_tracks.csv, line 1: no column 'xVelocity'",
    ),
    "misnamed column after blank lines": (
        lambda d: (d / "data" / "01_tracks.csv").write_text(
            "\n\n" + (d / "data" / "01_tracks.csv").read_text().replace("xVelocity", "xVel")
        ),
        "01_tracks.csv, line 3: no column 'xVelocity'",
    ),
    "not a number": (
        lambda d: _break(d / "data" / "01_tracks.csv", "\n1,1,", "\n1,one,"),
        "01_tracks.csv, line 2: column 'id' is not a finite number: 'one'",
    ),
    "infinite": (
        lambda d: _break(d / "data" / "01_tracks.csv", "\n1,1,", "\n1,inf,"),
        "01_tracks.csv, line 2: column 'id' is not a finite number: 'inf'",
    ),
    "truncated row": (
        lambda d: (d / "data" / "01_tracks.csv").write_text(
            (d / "data" / "01_tracks.csv").read_text()[:-40]
        ),
        "01_tracks.csv, line 7: column",
    ),
    "unknown class": (
        lambda d: _break(d / "data" / "01_tracksMeta.csv", "Truck", "Spaceship"),
        "01_tracksMeta.csv, line 2: unknown class 'Spaceship'",
    ),
    # past 2^53 a float64 id no longer holds the number (cast to int64 it would wrap)
    "huge id": (
        lambda d: _break(d / "data" / "01_tracks.csv", "\n1,1,", "\n1,100000000000000000000,"),
        "01_tracks.csv, line 2: column 'id' must be from -1 to 2^53",
    ),
    "negative frame": (
        lambda d: _break(d / "data" / "01_tracks.csv", "\n1,1,", "\n-5,1,"),
        "01_tracks.csv, line 2: column 'frame' must be from -1 to 2^53",
    ),
    "no rows": (
        lambda d: (d / "data" / "01_tracks.csv").write_text(
            (d / "data" / "01_tracks.csv").read_text().splitlines()[0] + "\n"
        ),
        "01_tracks.csv: no frame (the tracks file has no rows)",
    ),
    # a rate near 0 puts the frames ages apart: the replay never ended (PET's search)
    "tiny frame rate": (
        lambda d: _break(d / "data" / "01_recordingMeta.csv", "\n1,25.0,", "\n1,1e-09,"),
        "01_recordingMeta.csv, line 2: frameRate 1e-09 Hz is outside 1-1000 Hz",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_recordings_are_refused_in_one_line_and_nothing_is_written(tmp_path, case):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=3, count=2))
    damage, message = BAD_INPUTS[case]
    damage(tmp_path / "rec")
    out = tmp_path / "out"
    result = risknet("replay", str(tmp_path / "rec"), "--format", "highd", "--out", str(out),
                     "--no-zenoh", check=False)  # fmt: skip
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1
    assert message in result.stderr
    assert not out.exists()


READER_REFUSALS = {
    "fractional frame": (
        "01_tracks.csv", "\n1,1,", "\n1.5,1,",
        "01_tracks.csv, line 2: column 'frame' is not a whole number: '1.5'",
    ),
    "twice in a frame": (
        "01_tracks.csv", "\n2,1,", "\n1,1,",
        "01_tracks.csv, line 3: track 1 appears twice in frame 1 (also on line 2)",
    ),
    # pandas skips blank lines: the line named is still the file's own
    "fractional frame after blank lines": (
        "01_tracks.csv", "\n1,1,", "\n\n  \n1.5,1,",
        "01_tracks.csv, line 4: column 'frame' is not a whole number: '1.5'",
    ),
    "twice in a frame after a blank line": (
        "01_tracks.csv", "\n2,1,", "\n\n1,1,",
        "01_tracks.csv, line 4: track 1 appears twice in frame 1 (also on line 2)",
    ),
    "meta id twice": (
        "01_tracksMeta.csv", "\n2,4.5,", "\n1,4.5,",
        "01_tracksMeta.csv, line 3: id 1 appears twice (also on line 2)",
    ),
    "track unknown to meta": (
        "01_tracks.csv", "\n1,2,", "\n1,9,",
        "01_tracks.csv, line 5: id 9 is not in 01_tracksMeta.csv",
    ),
    "driving direction": (
        "01_tracksMeta.csv", ",Truck,2,", ",Truck,3,",
        "01_tracksMeta.csv, line 2: drivingDirection 3 (expected 1, moving -x, or 2",
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(READER_REFUSALS))
def test_the_highd_reader_names_the_file_and_line_of_what_it_refuses(tmp_path, case):
    # in this process: the CLI's one-line refusal of a RecordingError is tested above
    write_highd(tmp_path, highd_vehicles(n_frames=3, count=2))
    name, old, new, message = READER_REFUSALS[case]
    _break(tmp_path / "data" / name, old, new)
    with pytest.raises(RecordingError) as caught:
        read_highd(tmp_path)
    assert message in str(caught.value)
    assert str(caught.value).startswith(str(tmp_path / "data" / name))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--format", "nope"], "invalid choice: 'nope'"),
        (["--format", "highd", "--recording", "3"], "no recording 3 (it holds 01)"),
        (["--format", "highd", "--step-length", "0.03"], "not a whole number of frames"),
        (["--format", "highd", "--step-length", "nan"], "must be a positive number of seconds"),
        (["--format", "highd", "--step-length", "inf"], "must be a positive number of seconds"),
        (["--format", "highd", "--run-id", "a b"], "run id 'a b': use 1-128 letters"),
        (["--format", "highd", "--from", "100"], "no frame from 100 s on (--from)"),
    ],
)
def test_unknown_format_recording_or_step_is_refused(tmp_path, args, message):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=3, count=2))
    out = tmp_path / "out"
    result = risknet("replay", str(tmp_path / "rec"), *args, "--out", str(out), "--no-zenoh",
                     check=False)  # fmt: skip
    assert result.returncode == 2 and message in result.stderr
    assert not out.exists()


def test_a_run_id_already_in_the_dataset_is_refused_and_the_run_kept(tmp_path):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=3, count=2))
    out = tmp_path / "out"
    argv = ["replay", str(tmp_path / "rec"), "--format", "highd", "--out", str(out),
            "--run-id", "r1", "--no-zenoh", "--no-progress"]  # fmt: skip
    args = build_parser().parse_args(argv)  # the command's own function, in this process
    assert args.func(args) == 0
    before = pq.read_table(out / "runs.parquet").to_pylist()
    args = build_parser().parse_args(argv)
    with pytest.raises(UserError, match="run r1 already has data under"):
        args.func(args)
    assert pq.read_table(out / "runs.parquet").to_pylist() == before


def test_a_run_id_stored_under_another_scenario_is_refused_and_its_row_kept(tmp_path):
    # the same id replayed from another format: the Parquet sink's own check sees only
    # its scenario's partitions, and the run's runs.parquet row would be replaced
    write_highd(tmp_path / "hd", highd_vehicles(n_frames=3, count=2))
    write_ind(tmp_path / "ind", n_frames=10)
    out = tmp_path / "out"
    common = ["--out", str(out), "--run-id", "x", "--no-zenoh", "--no-progress"]
    args = build_parser().parse_args(["replay", str(tmp_path / "hd"), "--format", "highd",
                                      *common])  # fmt: skip
    assert args.func(args) == 0
    before = pq.read_table(out / "runs.parquet").to_pylist()
    args = build_parser().parse_args(["replay", str(tmp_path / "ind"), "--format", "ind",
                                      *common])  # fmt: skip
    with pytest.raises(UserError, match="run x already has data under"):
        args.func(args)
    assert pq.read_table(out / "runs.parquet").to_pylist() == before
    assert not list(out.glob("*/scenario=replay-ind"))


def test_a_runs_file_that_cannot_be_read_is_refused_and_left_as_it_is(tmp_path):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=3, count=2))
    out = tmp_path / "out"
    out.mkdir()
    (out / "runs.parquet").write_bytes(b"not parquet")
    result = risknet("replay", str(tmp_path / "rec"), "--format", "highd", "--out", str(out),
                     "--no-zenoh", "--no-progress", check=False)  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("risknet: error:") and "runs.parquet: cannot read it" in (
        result.stderr
    )
    assert len(result.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in out.iterdir()) == ["runs.parquet"]  # no partition made
    assert (out / "runs.parquet").read_bytes() == b"not parquet"
    result = risknet("export", str(out), "--run", "x", "--format", "highd", "--out",
                     str(tmp_path / "e"), check=False)  # fmt: skip
    assert result.returncode == 2 and "runs.parquet: cannot read it" in result.stderr


def test_a_folder_without_recordings_is_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    result = risknet("replay", str(tmp_path / "empty"), "--format", "ind", "--out",
                     str(tmp_path / "out"), "--no-zenoh", check=False)  # fmt: skip
    assert result.returncode == 2 and "no recording files" in result.stderr
    assert not (tmp_path / "out").exists()


def test_files_beside_an_empty_data_folder_are_found(tmp_path):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=3, count=2))
    flat = tmp_path / "flat"
    (tmp_path / "rec" / "data").rename(flat)  # the three files directly in flat/
    (flat / "data").mkdir()  # and an unrelated, empty data/ beside them
    rec, _ = read_highd(flat)
    assert rec.recording_id == 1


def test_exid_lanelets_become_lanes_and_lead_ids_leaders(tmp_path):
    write_ind(tmp_path, n_frames=3)
    tracks_file = tmp_path / "data" / "01_tracks.csv"
    tracks = pd.read_csv(tracks_file)
    tracks["laneletId"] = np.where(tracks["trackId"] == 2, "", "1520;1521")
    # exiD names the leader itself: here the pedestrian's neighbour car 1 leads car 0
    tracks["leadId"] = np.where(tracks["trackId"] == 0, 1, -1)
    tracks.to_csv(tracks_file, index=False)
    rec = read_drone(tmp_path, "exid")
    first = next(frames(rec))
    car0 = list(first.agent_id).index("0")
    assert first.lane[car0] == "1520"
    assert first.leader_id[car0] == "1"
    assert first.leader_gap[car0] == pytest.approx(20.0 - 4.5)


def _replay_here(recording, out, run_id: str) -> None:
    """The replay as `risknet replay` runs it, in this process (a quick setup)."""
    from bridge.recordings.replay import ReplaySpec, replay

    replay(ReplaySpec(recording=read_highd(recording)[0], out=out, run_id=run_id))


def test_export_refuses_a_missing_run_and_writes_nothing(tmp_path):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=5, count=2))
    data = tmp_path / "data"
    _replay_here(tmp_path / "rec", data, "r1")
    out = tmp_path / "out"
    result = risknet("export", str(data), "--run", "r2", "--format", "ssam", "--out", str(out),
                     check=False)  # fmt: skip
    assert result.returncode == 2 and "no run 'r2' (runs: r1)" in result.stderr
    result = risknet("export", str(tmp_path / "rec"), "--run", "r1", "--format", "ind",
                     "--out", str(out), check=False)  # fmt: skip
    assert result.returncode == 2 and "no runs.parquet" in result.stderr
    assert not out.exists()


def test_a_replayed_highd_run_exports_back_to_highd(tmp_path):
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=5, count=2))
    data = tmp_path / "data"
    _replay_here(tmp_path / "rec", data, "r1")
    risknet("export", str(data), "--run", "r1", "--format", "highd", "--out", str(tmp_path / "x"))
    again = pd.read_csv(tmp_path / "x" / "data" / "01_tracks.csv").sort_values(["frame", "id"])
    original = pd.read_csv(tmp_path / "rec" / "data" / "01_tracks.csv").sort_values(["frame", "id"])
    # the same dhw (same corner to same corner) and speeds, frame by frame
    assert again["dhw"].to_numpy() == pytest.approx(original["dhw"].to_numpy())
    assert again["xVelocity"].to_numpy() == pytest.approx(original["xVelocity"].to_numpy())
    # and highD's ttc, dhw over the closing speed, where the pair closes in
    assert again["ttc"].to_numpy() == pytest.approx(original["ttc"].to_numpy())
    # a second export of recording 01 into that folder would replace it: refused
    first = {p.name: p.read_bytes() for p in (tmp_path / "x" / "data").iterdir()}
    for args, message in (
        (["--format", "highd"], "01_highway.png exists already"),
        (["--format", "ind", "--recording", "100"], "from 1 to 99"),
    ):
        result = risknet("export", str(data), "--run", "r1", *args, "--out", str(tmp_path / "x"),
                         check=False)  # fmt: skip
        assert result.returncode == 2 and message in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in (tmp_path / "x" / "data").iterdir()} == first
    risknet("export", str(data), "--run", "r1", "--format", "highd", "--recording", 2,
            "--out", str(tmp_path / "x"))  # fmt: skip
    assert (tmp_path / "x" / "data" / "02_tracks.csv").exists()


def test_an_export_that_fails_midway_leaves_no_half_recording(tmp_path):
    # a full disk or a file in the way at the third file: the two written before it
    # would be left, and every retry refused ("01_tracks.csv exists already")
    write_highd(tmp_path / "rec", highd_vehicles(n_frames=5, count=2))
    data = tmp_path / "data"
    _replay_here(tmp_path / "rec", data, "r1")
    out = tmp_path / "x"
    blocker = out / "data" / ".01_recordingMeta.csv.tmp"
    blocker.mkdir(parents=True)
    (blocker / "keep").write_text("x")
    result = risknet("export", str(data), "--run", "r1", "--format", "ind", "--out", str(out),
                     check=False)  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "01_recordingMeta.csv: cannot write it" in result.stderr
    assert sorted(p.name for p in (out / "data").iterdir()) == [blocker.name]
    # a folder in the way of the data folder itself: one line too
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "data").write_text("a file")
    result = risknet("export", str(data), "--run", "r1", "--format", "ind", "--out",
                     str(tmp_path / "y"), check=False)  # fmt: skip
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    # once the way is clear the same export goes through
    (blocker / "keep").unlink()
    blocker.rmdir()
    risknet("export", str(data), "--run", "r1", "--format", "ind", "--out", str(out))
    assert len(list((out / "data").glob("01_*"))) == 5


def test_a_strided_replay_exports_at_its_own_times(tmp_path):
    """A 25 Hz recording replayed at 0.2 s keeps the source's frame numbers (5, 10, ...)
    as steps; exported at 5 Hz it must keep its times, not run five times slower."""
    from bridge.recordings.export import export_run
    from bridge.recordings.replay import ReplaySpec, replay

    write_highd(tmp_path / "rec", highd_vehicles(n_frames=30, count=2))
    data = tmp_path / "data"
    replay(ReplaySpec(recording=read_highd(tmp_path / "rec")[0], out=data, run_id="s5",
                      step_length=0.2))  # fmt: skip
    strided = read_table(data, "agents").to_pandas()
    assert strided["step"].min() > 1  # the source's frame numbers, not 0, 1, ...
    for fmt, read in (("highd", read_highd), ("ind", lambda p: (read_drone(p, "ind"),))):
        out = tmp_path / fmt
        export_run(data, "s5", fmt, out, 1)
        rec = read(out)[0]
        assert rec.frame_rate == pytest.approx(5.0)
        again = tmp_path / f"again-{fmt}"
        replay(ReplaySpec(recording=rec, out=again, run_id="back"))
        back = read_table(again, "agents").to_pandas()
        assert sorted(back["time"].round(6).unique()) == sorted(
            strided["time"].round(6).unique()
        ), fmt


def test_a_sink_that_fails_to_close_leaves_a_failed_row_and_the_data(tmp_path):
    """As a run does: the other sinks close, the row says failed with the reason (it
    stayed 'running'), and the failure is raised afterwards."""
    from bridge.recordings.replay import ReplaySpec, replay

    class FullDisk:
        def write(self, state, scores):
            pass

        def close(self, status):
            raise OSError(28, "No space left on device")

    write_highd(tmp_path / "rec", highd_vehicles(n_frames=5, count=2))
    out = tmp_path / "data"
    spec = ReplaySpec(recording=read_highd(tmp_path / "rec")[0], out=out, run_id="r1")
    with pytest.raises(OSError, match="No space left"):
        replay(spec, sinks=[lambda run_id, scenario: FullDisk()])
    (row,) = pq.read_table(out / "runs.parquet").to_pylist()
    assert row["status"] == "failed" and "No space left on device" in row["error"]
    assert read_table(out, "agents").num_rows == row["agent_steps"] > 0
    assert not list(out.rglob("*.tmp"))
