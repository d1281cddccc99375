"""The predictor's training and evaluation read replayed recordings like simulated runs:
the recording number is the seed (the split), and highD scenes are highway scenes."""

from __future__ import annotations

import json

from helpers import risknet
from synthetic import highd_vehicles, write_highd

from bridge.recordings.highd import read_highd
from bridge.recordings.replay import ReplaySpec, replay
from risknet.predict.config import TrainConfig
from risknet.predict.train import train


def test_train_and_evaluate_on_replayed_highd_recordings(tmp_path):
    for number in (1, 2, 3):
        write_highd(tmp_path / "rec", highd_vehicles(n_frames=300, seed=number, count=4), number)
        # what `risknet replay --recording N --step-length 0.2` runs, in this process
        recording, _ = read_highd(tmp_path / "rec", number)
        run_id = f"replay-highd-r{number:02d}"
        replay(ReplaySpec(recording, tmp_path / "data", run_id, step_length=0.2))
    # what `risknet train --data` runs, with a short calibration stage (the command's
    # fixed 1,000 batches take minutes)
    cfg = TrainConfig(epochs=1, train_seeds="1", val_seeds="2", calibration_batches=2)
    card = train(tmp_path / "data", tmp_path / "model.pt", cfg)
    assert card["data"]["train"]["targets"] > 0
    assert len(card["data"]["train_runs"]) == 1 and card["data"]["train_runs"][0].endswith("-r01")
    result = risknet("evaluate", "--model", str(tmp_path / "model.pt"), "--data",
                     str(tmp_path / "data"), "--seeds", "3", "--json")  # fmt: skip
    report = json.loads(result.stdout)
    overall = report["overall"]["model"]
    assert overall["n"] > 0
    assert {"ade", "fde", "apde", "anll", "fnll"} <= set(overall)
    # 4 vehicles at constant speed, seen for 12 s at 5 Hz: every target is a highway one
    assert report["per_family"]["highway"]["model"]["n"] == overall["n"]
