"""The predictor's training and evaluation read replayed recordings like simulated runs:
the recording number is the seed (the split), and highD scenes are highway scenes."""

from __future__ import annotations

import json

from helpers import risknet
from synthetic import highd_vehicles, write_highd

from bridge.cli import build_parser
from bridge.recordings.highd import read_highd
from bridge.recordings.replay import ReplaySpec, replay
from risknet.predict import checkpoint


def test_train_and_evaluate_on_replayed_highd_recordings(tmp_path):
    for number in (1, 2, 3):
        write_highd(tmp_path / "rec", highd_vehicles(n_frames=300, seed=number, count=4), number)
        # what `risknet replay --recording N --step-length 0.2` runs, in this process
        recording, _ = read_highd(tmp_path / "rec", number)
        run_id = f"replay-highd-r{number:02d}"
        replay(ReplaySpec(recording, tmp_path / "data", run_id, step_length=0.2))
    model = tmp_path / "model.pt"
    result = risknet("train", "--data", tmp_path / "data", "--out", model, "--epochs", 1,
                     "--train-seeds", 1, "--val-seeds", 2, "--calibration-batches", 2,
                     "--no-progress")  # fmt: skip
    assert result.stdout.startswith(f"wrote {model}:")
    _, _, card = checkpoint.load(model)
    assert card["data"]["train"]["targets"] > 0
    assert len(card["data"]["train_runs"]) == 1 and card["data"]["train_runs"][0].endswith("-r01")
    # the stage ran for the batches asked for: its history ends at batch 2
    assert card["training"]["calibration_batches"] == 2
    assert card["calibration"]["stage"][-1]["batch"] == 2
    result = risknet("evaluate", "--model", model, "--data", tmp_path / "data", "--seeds", 3,
                     "--json")  # fmt: skip
    report = json.loads(result.stdout)
    overall = report["overall"]["model"]
    assert overall["n"] > 0
    assert {"ade", "fde", "apde", "anll", "fnll"} <= set(overall)
    # 4 vehicles at constant speed, seen for 12 s at 5 Hz: every target is a highway one
    assert report["per_family"]["highway"]["model"]["n"] == overall["n"]
    # constant speed: constant velocity is exact up to the stored precision, and the
    # baselines are scored on the same targets as the model
    cv = report["overall"]["constant_velocity"]
    assert cv["n"] == overall["n"] and cv["ade"] < 0.05 and cv["fde"] < 0.1, cv
    assert report["overall"]["constant_acceleration"]["ade"] < 0.05


def test_train_refuses_a_negative_calibration_stage(tmp_path, capsys):
    # the command's own function, in this process (a fresh one only adds torch's import)
    args = build_parser().parse_args(
        ["train", "--data", str(tmp_path), "--out", str(tmp_path / "m.pt"),
         "--calibration-batches", "-1"]
    )  # fmt: skip
    assert args.func(args) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "risknet: error: --calibration-batches -1: must be 0 or more"
    ]
    assert not (tmp_path / "m.pt").exists()


def test_train_refuses_an_unwritable_checkpoint_before_training(tmp_path, capsys):
    (tmp_path / "agents").mkdir()  # a dataset root as far as the checks go
    for out, message in ((tmp_path, "is a folder"), ("/proc/risknet/m.pt", "cannot write")):
        args = build_parser().parse_args(["train", "--data", str(tmp_path), "--out", str(out)])
        assert args.func(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
