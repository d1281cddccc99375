"""Exports of a real SUMO run: lxd-io reads the highD and inD files, SUMO's own trj writer
agrees with ours record by record, and the replayed highD export scores as the run did."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from helpers import read_table, risknet

from bridge.recordings.ssam import read_trj

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def sumo_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    fcd = root / "fcd.xml"
    risknet("run", "highway", "--duration", "4", "--no-zenoh", "--no-progress",
            "--out", str(root / "data"),
            "--sumo-args", f"--fcd-output {fcd} --precision 6")  # fmt: skip
    run_id = pq.read_table(root / "data" / "runs.parquet").column("run_id")[0].as_py()
    return root, run_id, fcd


def _export(root: Path, run_id: str, fmt: str) -> Path:
    out = root / f"export-{fmt}"
    if not out.exists():
        risknet("export", str(root / "data"), "--run", run_id, "--format", fmt, "--out", str(out))
    return out


def test_round_trip_highd_export_replays_to_the_same_scores(sumo_run):
    root, run_id, _ = sumo_run
    out = _export(root, run_id, "highd")
    proc = risknet("replay", str(out), "--format", "highd", "--out", str(root / "replayed"),
                   "--no-zenoh", "--no-progress", "--compare")  # fmt: skip
    assert "Warning" not in proc.stderr, proc.stderr  # inf - inf in the comparison
    ids = pd.read_csv(out / "data" / "01_risknetIds.csv")
    name = dict(zip(ids["id"].astype(str), ids["agent_id"], strict=True))
    original = read_table(root / "data", "pairs").to_pandas()
    replayed = read_table(root / "replayed", "pairs").to_pandas()
    for table in (original, replayed):
        for col in ("ego_id", "other_id"):
            table[col] = table[col].astype(str)
    for col in ("ego_id", "other_id"):
        replayed[col] = replayed[col].map(name)
    # the pairs of the original whose agents were both in the recorded segment
    agents = read_table(root / "replayed", "agents").to_pandas()
    inside = set(zip(agents["step"], agents["agent_id"].astype(str).map(name), strict=True))
    keep = [
        (s, e) in inside and (s, o) in inside
        for s, e, o in zip(original.step, original.ego_id, original.other_id, strict=True)
    ]
    expected = original[keep]
    joined = expected.merge(replayed, on=["step", "ego_id", "other_id"], suffixes=("", "_r"))
    assert len(joined) == len(expected) == len(replayed) > 1000
    measures = [c for c in ("field", "energy", "alpha_lon", "alpha_lat", "distance", "ttc",
                            "thw", "drac", "ttc_2d", "rss_lon", "rss_lat", "drf")
                if c in original.columns]  # fmt: skip
    assert {"field", "ttc", "thw"} <= set(measures)
    for col in measures:
        a = joined[col].to_numpy(np.float64)
        b = joined[f"{col}_r"].to_numpy(np.float64)
        np.testing.assert_allclose(b, a, rtol=2e-6, atol=1e-6, err_msg=col)
    assert np.isfinite(joined["ttc"]).any() and np.isfinite(joined["thw"]).any()


@pytest.mark.parametrize("fmt", ["highd", "ind"])
def test_lxd_io_reads_the_exports(sumo_run, fmt):
    from lxd_io import Dataset

    root, run_id, _ = sumo_run
    out = _export(root, run_id, fmt)
    dataset = Dataset(out)
    assert dataset.recording_ids == [1]
    recording = dataset.get_recording(1)
    tracks = pd.read_csv(out / "data" / "01_tracks.csv")
    id_column = "id" if fmt == "highd" else "trackId"
    first = int(tracks[id_column].iloc[0])
    track = recording.get_track(first)
    frames = track.get_data("frame")
    assert list(frames) == list(tracks.loc[tracks[id_column] == first, "frame"])
    speed_column = "xVelocity"
    assert track.get_data(speed_column) == pytest.approx(
        tracks.loc[tracks[id_column] == first, speed_column].to_numpy()
    )
    if fmt == "highd":
        assert set(recording.frames) >= set(tracks["frame"])
        assert track.get_meta_data("class") in ("Car", "Truck")


def test_our_trj_agrees_with_sumos_trace_exporter(sumo_run, isolated_net_cache):
    import sumo

    root, run_id, fcd = sumo_run
    ours = read_trj(_export(root, run_id, "ssam") / f"{run_id}.trj")
    net = next((isolated_net_cache / "nets").glob("highway-*/net.net.xml"))
    theirs_path = root / "sumo.trj"
    exporter = Path(sumo.SUMO_HOME) / "tools" / "traceExporter.py"
    subprocess.run([sys.executable, str(exporter), "-i", str(fcd), "-n", str(net),
                    "--trj-output", str(theirs_path)], check=True, capture_output=True)  # fmt: skip
    theirs = read_trj(theirs_path)
    assert ours["version"] == theirs["version"] == 3.0
    # SUMO's writer appends one empty step after the last
    assert theirs["steps"][-1][1].size == 0
    assert len(ours["steps"]) == len(theirs["steps"]) - 1 == 40
    fields = ("id", "link", "lane", "front_x", "front_y", "speed")
    for (t_ours, a), (t_sumo, b) in zip(ours["steps"], theirs["steps"], strict=False):
        assert t_ours == t_sumo and a.size == b.size > 0
        for name in fields:
            np.testing.assert_allclose(a[name], b[name], rtol=1e-6, atol=1e-4, err_msg=name)
        # the rear: front minus SUMO's fixed 4.8 m against each agent's own length
        heading_x = (a["front_x"] - a["rear_x"]) / a["length"]
        np.testing.assert_allclose(b["front_x"] - b["rear_x"], 4.8 * heading_x, atol=5e-4)
