"""Risk forecasting in a real run: the columns, the forecasts table, the topic, riskmap."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from helpers import read_table, risknet

from bridge.sim.riskmap import _frames
from risknet.config import EngineConfig
from risknet.frame import PairIndex
from risknet.predict.forecast import kinematic_forecast
from risknet.probabilistic import ModeForecast, forecast_risk


def test_a_cv_forecast_is_x_plus_v_t_exactly(frame_factory):
    frame = frame_factory(
        [dict(id="a", x=3.0, y=-2.0, heading=0.3, speed=12.0),
         dict(id="b", x=-40.0, y=7.5, heading=2.0, speed=0.0)]
    )  # fmt: skip
    fc = kinematic_forecast(frame, "cv", "highway")
    t = 0.2 * np.arange(1, 26)
    expected_x = frame.x[:, None] + frame.vx[:, None] * t
    expected_y = frame.y[:, None] + frame.vy[:, None] * t
    assert np.array_equal(fc.positions[:, 0, :, 0], expected_x)
    assert np.array_equal(fc.positions[:, 0, :, 1], expected_y)
    assert fc.probabilities.tolist() == [[1.0], [1.0]]
    # the fitted covariance grows along the heading and is rotated with it
    cov = fc.covariances[0, 0]
    assert np.all(np.diff(np.trace(cov, axis1=-2, axis2=-1)) > 0)
    along = np.array([np.cos(0.3), np.sin(0.3)])
    assert along @ cov[-1] @ along > 5 * (
        np.array([-along[1], along[0]]) @ cov[-1] @ [-along[1], along[0]]
    )


@pytest.mark.sumo
def test_stored_forecasts_give_back_the_runs_risk_forecast(tmp_path):
    out = tmp_path / "data"
    risknet("run", "highway", "--duration", 6, "--out", out, "--no-progress", "--no-zenoh",
            "--forecast", "--forecast-model", "cv", "--store-forecasts")  # fmt: skip
    agents = read_table(out, "agents")
    pairs = read_table(out, "pairs")
    forecasts = read_table(out, "forecasts")
    assert pq.read_table(out / "runs.parquet").column("forecast").to_pylist() == ["cv"]
    times = sorted(set(forecasts.column("time").to_pylist()))
    assert len(times) == 30  # every 0.2 s of the 6 s
    # null between forecast steps, set on them
    steps = pairs.column("step").to_numpy()
    values = pairs.column("risk_forecast").to_pandas()
    assert values[steps % 2 == 1].isna().all()
    assert (steps % 2 == 0).sum() > 0 and values[steps % 2 == 0].notna().all()
    worst = 0.0
    for t in times[::5]:
        frame = _frames(agents.filter(pc.abs(pc.subtract(pc.field("time"), t)) < 1e-6))[0]
        rows = forecasts.filter(pc.abs(pc.subtract(pc.field("time"), t)) < 1e-6).to_pandas()
        rows["agent_id"] = rows["agent_id"].astype(str)
        rows = rows.sort_values(["agent_id", "mode", "k"])
        ids = rows["agent_id"].drop_duplicates().tolist()
        index = {str(a): k for k, a in enumerate(frame.agent_id)}
        h = 25
        cv = rows[["x", "y"]].to_numpy().reshape(len(ids), 1, h, 2)
        # cv: the stored mode is the agent's x + v t (float64 columns)
        k = np.array([index[a] for a in ids])
        tt = 0.2 * np.arange(1, h + 1)
        assert np.allclose(cv[:, 0, :, 0], frame.x[k, None] + frame.vx[k, None] * tt)
        cov = np.stack([rows["sxx"], rows["sxy"], rows["sxy"], rows["syy"]], -1).reshape(
            len(ids), 1, h, 2, 2
        )
        forecast = ModeForecast(index=k, prob=np.ones((len(ids), 1)), mean=cv, cov=cov)
        step_pairs = pairs.filter(pc.abs(pc.subtract(pc.field("time"), t)) < 1e-6).to_pandas()
        pi = PairIndex(
            np.array([index[str(a)] for a in step_pairs["ego_id"]], dtype=np.int32),
            np.array([index[str(a)] for a in step_pairs["other_id"]], dtype=np.int32),
        )
        engine = EngineConfig()
        again = forecast_risk(frame, pi, forecast, engine.field, engine.forecast)["risk_forecast"]
        stored = step_pairs["risk_forecast"].to_numpy()
        rel = np.abs(again - stored) / np.maximum(np.abs(again), 1e-9)
        worst = max(worst, float(rel.max(initial=0.0)))
        # the agents' R_i is the sum of their pairs' R_ij
        a = agents.filter(pc.abs(pc.subtract(pc.field("time"), t)) < 1e-6).to_pandas()
        a["agent_id"] = a["agent_id"].astype(str)
        by_ego = step_pairs.assign(ego=step_pairs["ego_id"].astype(str)).groupby("ego")
        sums = by_ego["risk_forecast"].sum()
        got = a.set_index("agent_id").loc[sums.index, "risk_forecast"]
        assert np.allclose(got.to_numpy(), sums.to_numpy(), rtol=1e-5)
    assert worst < 1e-5, worst  # float32 storage of the pairs column


@pytest.mark.sumo
def test_riskmap_recomputes_the_forecast_and_integrates_to_r_i(tmp_path):
    out = tmp_path / "data"
    risknet("run", "highway", "--duration", 4, "--out", out, "--no-progress", "--no-zenoh",
            "--forecast", "--forecast-model", "cv", "--run-id", "rm")  # fmt: skip
    proc = risknet("riskmap", out, "--run", "rm", "--time", 3.0, "--json")  # the run's cv
    summary = json.loads(proc.stdout)
    assert summary["model"] == "cv"
    pairs = read_table(out, "pairs").to_pandas()
    at = pairs[(pairs["time"] - 3.0).abs() < 1e-6]
    stored = at[at["ego_id"].astype(str) == summary["ego"]]["risk_forecast"].sum()
    assert summary["risk_forecast"] == pytest.approx(stored, rel=1e-5)
    assert summary["relative_difference"] < 0.02
    figure = tmp_path / "map.png"
    risknet("riskmap", out, "--run", "rm", "--time", 3.0, "--forecast-model", "cv",
            "--out", figure)  # fmt: skip
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # an --out that cannot be written: one line, exit 2, before the forecast
    for bad, message in ((tmp_path, "is a folder"), (Path("/proc/map.png"), "cannot write")):
        proc = risknet("riskmap", out, "--run", "rm", "--time", 3.0, "--forecast-model", "cv",
                       "--out", bad, check=False)  # fmt: skip
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
        assert message in proc.stderr, proc.stderr
    # times and cells that are no moment or no grid: one line, not a traceback
    for args, message in (
        (["--time", "inf"], "expected a simulated time of 0 s or more"),
        (["--time", "nan"], "expected a simulated time of 0 s or more"),
        (["--time", "3", "--cell", "1e-6"], "--cell expects a size from 0.05 to 100 m"),
    ):
        proc = risknet("riskmap", out, "--run", "rm", "--forecast-model", "cv", "--json", *args,
                       check=False)  # fmt: skip
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert message in proc.stderr, proc.stderr
    # at 0.2 s no agent has the history of a learned forecast: R_i and every pair's
    # risk are null in the JSON (NaN is no JSON), not 0 and NaN
    proc = risknet("riskmap", out, "--run", "rm", "--time", 0.2, "--forecast-model", "learned",
                   "--json")  # fmt: skip
    early = json.loads(proc.stdout, parse_constant=lambda name: pytest.fail(name))
    assert early["risk_forecast"] is None and early["relative_difference"] is None
    assert early["pairs"] and set(early["pairs"].values()) == {None}
    # a run whose row is there but whose tables are not
    shutil.rmtree(out / "pairs")
    proc = risknet("riskmap", out, "--run", "rm", "--time", 3.0, "--forecast-model", "cv",
                   "--json", check=False)  # fmt: skip
    assert proc.returncode == 2 and "missing (the run's pairs table)" in proc.stderr
    shutil.rmtree(out / "agents")
    proc = risknet("riskmap", out, "--run", "rm", "--time", 3.0, "--forecast-model", "cv",
                   "--json", check=False)  # fmt: skip
    assert proc.returncode == 2 and "missing (the run's agents table)" in proc.stderr


def test_riskmap_on_a_runs_file_that_cannot_be_read_is_one_line(tmp_path):
    (tmp_path / "runs.parquet").write_bytes(b"not parquet")
    proc = risknet("riskmap", tmp_path, "--run", "r", "--time", 1.0, "--json", check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "runs.parquet: cannot read it" in proc.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "highway", "--forecast", "--forecast-model", "nope"], "invalid choice: 'nope'"),
        (["run", "highway", "--set", "forecast.omega=x"], "omega"),
        (["run", "highway", "--store-forecasts"], "store_forecasts needs a forecast model"),
        (["run", "highway", "--forecast", "--step-length", "0.15"], "divides 0.2 s"),
        # the run's forecasts are 25 steps of 0.2 s: refused before the run, not at
        # its first forecast step with a traceback and a failed row
        (["run", "highway", "--forecast", "--set", "forecast.steps=30"], "ask at most 25"),
        (["run", "highway", "--forecast", "--set", "forecast.dt_s=0.1"], "made every 0.2 s"),
    ],
)
def test_bad_forecast_options_are_one_line_and_exit_2(tmp_path, args, message):
    proc = risknet(*args, "--out", tmp_path / "o", check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.sumo
def test_a_checkpoint_that_does_not_load_is_one_line(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    proc = risknet("run", "highway", "--duration", 2, "--forecast", "--forecast-checkpoint", bad,
                   "--out", tmp_path / "o", "--no-zenoh", check=False)  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a readable predictor checkpoint" in lines[0], proc.stderr
    assert not (tmp_path / "o" / "runs.parquet").exists()


@pytest.mark.sumo
def test_the_demo_loads_the_learned_predictor_once(tmp_path, monkeypatch):
    from bridge.cli import main
    from risknet.predict.api import TrajectoryPredictor

    loads = []
    real = TrajectoryPredictor.load.__func__

    def counting(cls, path=None):
        loads.append(path)
        return real(cls, path)

    monkeypatch.setattr(TrajectoryPredictor, "load", classmethod(counting))
    argv = ["demo", "--duration", "0.6", "--forecast-model", "learned", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "demo")]) == 0
    assert loads == [None]  # three runs, one checkpoint load
    forecast = read_table(tmp_path / "demo", "pairs").column("risk_forecast")
    assert forecast.null_count < len(forecast)  # the shared predictor did forecast


@pytest.mark.sumo
def test_the_run_row_names_the_checkpoint_by_its_hash(tmp_path):
    import hashlib
    import shutil

    from risknet.predict import checkpoint

    shipped = Path(checkpoint.__file__).parent / "checkpoints" / "predictor.pt"
    mine = tmp_path / "mine.pt"
    shutil.copy(shipped, mine)
    risknet("run", "highway", "--duration", 0.4, "--forecast", "--forecast-checkpoint", mine,
            "--out", tmp_path / "o", "--no-zenoh", "--no-progress")  # fmt: skip
    digest = hashlib.sha256(mine.read_bytes()).hexdigest()[:12]
    row = pq.read_table(tmp_path / "o" / "runs.parquet").to_pylist()[0]
    assert row["forecast"] == f"learned:{digest}" and row["status"] == "completed"


def test_the_predictor_counts_the_history_steps_of_each_agent(frame_factory):
    from risknet.predict.api import TrajectoryPredictor

    def frame(k, *ids):
        return frame_factory([dict(id=a, x=float(i), y=0.0, heading=0.0, speed=1.0)
                              for i, a in enumerate(ids)], step=2 * k, time=0.2 * k)  # fmt: skip

    frames = [frame(0, "a", "b"), frame(1, "b", "c"), frame(2, "c", "a", "d")]
    predictor = TrajectoryPredictor.load()
    # a: frames 1 and 3; c: 2 and 3; d: only the last; b is not in the last frame
    assert predictor.predict(frames).history_steps.tolist() == [2, 2, 1]
    assert predictor.predict(frames[-1:]).history_steps.tolist() == [1, 1, 1]
