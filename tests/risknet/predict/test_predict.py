"""The trajectory predictor: data, masking, EKF, metrics, training, checkpoint, API."""

from __future__ import annotations

import math
import time

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from risknet.predict import checkpoint, ekf, metrics
from risknet.predict.dataset import (
    FAMILIES,
    HORIZON,
    MAX_HISTORY,
    MAX_NEIGHBOURS,
    R_PRESENT,
    R_X,
    RAW,
    load_scenes,
    scenes_from_run,
    select_neighbours,
    select_neighbours_reference,
    tracks_from_frame,
)
from risknet.predict.losses import gaussian_log_prob, mixture_nll
from risknet.predict.model import ModelConfig, Predictor, batch_tensors

TINY = ModelConfig(hidden=16, decoder_hidden=16, attention=8, modes=3)


# -- a tiny synthetic dataset -------------------------------------------------------
def synthetic_agents(
    seed: int, duration: float = 20.0, dt: float = 0.1, n: int = 12
) -> pd.DataFrame:
    """Cars on a straight two-lane road (some braking, one changing lane), one late
    arrival and one early leaver; 0.1 s steps like SUMO's default."""
    rng = np.random.default_rng(seed)
    rows = []
    steps = int(round(duration / dt))
    x0 = rng.uniform(0, 200, n)
    v0 = rng.uniform(15, 30, n)
    acc = rng.choice([0.0, 0.0, -1.5, 1.0], n)
    lane = rng.integers(0, 2, n)
    x, v = x0.copy(), v0.copy()
    for k in range(1, steps + 1):
        t = k * dt
        a_now = np.where(v > 3.0, acc, np.maximum(acc, 0.0))
        x += v * dt + 0.5 * a_now * dt * dt
        v += a_now * dt
        for i in range(n):
            if i == 0 and t < 5.0:  # appears late
                continue
            if i == 1 and t > 12.0:  # leaves early
                continue
            y = -1.75 - 3.5 * lane[i]
            vy = 0.0
            if i == 2 and 6.0 < t < 9.0:  # a lane change
                vy = 3.5 / 3.0
            if i == 2 and t >= 6.0:
                y += 3.5 * min((t - 6.0) / 3.0, 1.0)
            rows.append(
                dict(
                    step=k,
                    time=round(t, 3),
                    agent_id=f"c{i}",
                    kind="car",
                    x=x[i],
                    y=y,
                    vx=v[i],
                    vy=vy,
                    heading=math.atan2(vy, v[i]),
                    speed=math.hypot(v[i], vy),
                    accel=a_now[i],
                    lane=f"e_{lane[i]}",
                )  # fmt: skip
            )
    return pd.DataFrame(rows)


def write_dataset(root, seeds=(1, 2), family="highway", **kw) -> None:
    runs = []
    for seed in seeds:
        run_id = f"{family}-s{seed}"
        df = synthetic_agents(seed, **kw)
        folder = root / "agents" / f"scenario={family}" / f"run={run_id}"
        folder.mkdir(parents=True)
        pq.write_table(
            pa.Table.from_pandas(df, preserve_index=False), folder / "part-00000.parquet"
        )
        runs.append({"run_id": run_id, "scenario": family, "seed": seed})
    pq.write_table(pa.Table.from_pylist(runs), root / "runs.parquet")


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict-data")
    write_dataset(root)
    return root


# -- data: shapes and masking ----------------------------------------------------------
def test_scene_shapes_resampling_and_masks():
    tracks = tracks_from_frame(synthetic_agents(1), "r", "highway", 1)
    assert np.allclose(np.diff(tracks.times), 0.2)  # 0.1 s input resampled to 5 Hz
    scenes = scenes_from_run(tracks, stride=5)
    m = scenes.raw.shape[0]
    assert scenes.raw.shape == (m, MAX_HISTORY, len(RAW))
    assert scenes.neighbours.shape == (m, 1 + MAX_NEIGHBOURS)
    assert scenes.future.shape == (scenes.n_targets, HORIZON, 2)
    # highway: 2 s of history, the first 5 of the 15 slots are masked
    cut = MAX_HISTORY - FAMILIES["highway"].history_steps
    assert (scenes.raw[:, :cut] == 0).all()
    assert (scenes.raw[:, cut:, R_PRESENT] <= 1).all()
    # the late arrival is present only from t = 5 s: earlier history steps are masked
    idx = list(tracks.agent_ids).index("c0")
    first = np.flatnonzero(tracks.present[:, idx])[0]
    assert tracks.times[first] == pytest.approx(5.0)
    # the early leaver is never a target once it has < 5 s of future left
    leaver = list(tracks.agent_ids).index("c1")
    last_seen = tracks.times[np.flatnonzero(tracks.present[:, leaver])[-1]]
    for s in range(scenes.n_scenes):
        t = scenes.scene_time[s]
        nodes = np.arange(scenes.node_start[s], scenes.node_start[s + 1])
        tnodes = scenes.target_node[scenes.target_scene == s]
        assert set(tnodes) <= set(nodes)
        if t + 5.0 > last_seen + 1e-6:
            # c1 may be a node (a neighbour), but not a target
            xs = scenes.raw[tnodes, -1, R_X]
            c1_x = tracks.data[np.argmin(np.abs(tracks.times - t)), leaver, R_X]
            assert not np.any(np.isclose(xs, c1_x))


def test_neighbours_nearest_within_radius_and_direction():
    xy = np.array([[0.0, 0], [10, 0], [20, 0], [300, 0], [5, 3]])
    heading = np.array([0.0, 0, 0, 0, math.pi])
    cfg = FAMILIES["highway"]  # 100 m, same direction only
    nb = select_neighbours(xy, heading, cfg, k=3)
    assert nb[0].tolist() == [0, 1, 2, -1]  # 300 m away and the oncoming car are out
    nb_any = select_neighbours(xy, heading, FAMILIES["roundabout"], k=3)
    assert nb_any[0].tolist() == [0, 4, 1, 2]  # nearest first, any direction within 50 m


@pytest.mark.parametrize("family", ["highway", "intersection"])
def test_neighbour_kernel_matches_the_dense_definition(family):
    """The grid kernel and the N x N reference pick the same neighbours, nearest first,
    on scenes from sparse to denser than k within the radius (random positions: no
    ties), with radius-edge and same-place cases added."""
    cfg = FAMILIES[family]
    rng = np.random.default_rng(3)
    for n, extent in ((1, 10.0), (2, 10.0), (40, 2000.0), (300, 400.0), (600, 150.0)):
        xy = rng.uniform(-extent, extent, (n, 2))
        heading = rng.uniform(-math.pi, math.pi, n)
        if n == 40:  # sparse: one exactly at the radius of agent 0 (kept), one just
            # beyond, one on the same spot (distance 0, nearest)
            xy[0] = 0.0
            xy[1] = [cfg.radius_m, 0.0]
            xy[2] = [0.0, -np.nextafter(cfg.radius_m, np.inf)]
            xy[3] = 0.0
            heading[1:4] = heading[0]
        fast = select_neighbours(xy, heading, cfg)
        ref = select_neighbours_reference(xy, heading, cfg)
        np.testing.assert_array_equal(fast, ref)
        if n == 40:
            assert fast[0, 1] == 3 and 1 in fast[0] and 2 not in fast[0]
        have = fast[:, 1:] >= 0
        assert (have[:, :-1] >= have[:, 1:]).all()  # the -1 padding comes last
    assert select_neighbours(np.zeros((0, 2)), np.zeros(0), cfg).shape == (0, 1 + MAX_NEIGHBOURS)


def test_masked_steps_do_not_change_the_prediction():
    torch.manual_seed(0)
    tracks = tracks_from_frame(synthetic_agents(1), "r", "intersection", 1)
    scenes = scenes_from_run(tracks, stride=5)
    batch = scenes.subset_scenes(np.arange(min(4, scenes.n_scenes)))
    bt = batch_tensors(batch)
    model = Predictor(TINY).eval()
    with torch.no_grad():
        a = model(bt["raw"], bt["kind"], bt["nb"], bt["bandwidth"], bt["target"])
        raw = bt["raw"].clone()
        absent = raw[..., R_PRESENT] < 0.5
        assert absent.any()
        noise = torch.randn_like(raw) * 100
        noise[..., R_PRESENT] = 0
        raw[absent] += noise[absent]  # garbage where the agent is absent
        b = model(raw, bt["kind"], bt["nb"], bt["bandwidth"], bt["target"])
    for x, y in zip(a, b, strict=True):
        assert torch.allclose(x, y, atol=1e-5)
    pos, cov, logits = a
    n = bt["target"].shape[0]
    assert pos.shape == (n, TINY.modes, HORIZON, 2)
    assert cov.shape == (n, TINY.modes, HORIZON, 2, 2)
    assert logits.shape == (n, TINY.modes)


# -- EKF ---------------------------------------------------------------------------------
def test_ekf_covariance_symmetric_positive_definite_and_growing():
    torch.manual_seed(1)
    raw = torch.randn(50, HORIZON, 3) * 2
    f, g = ekf.transition()
    lam = ekf.initial_covariance((50,))
    chol = ekf.cholesky_2x2(raw)
    seq = []
    for p in range(HORIZON):
        lam = ekf.step_covariance(lam, chol[:, p], f, g)
        assert torch.allclose(lam, lam.transpose(-1, -2))
        assert (torch.linalg.eigvalsh(lam.double()) > 0).all()
        seq.append(lam[:, :2, :2])
    seq = torch.stack(seq, 1)
    # the position covariance grows: every increment is positive semi-definite
    inc = torch.linalg.eigvalsh((seq[:, 1:] - seq[:, :-1]).double())
    assert (inc > -1e-7).all()
    assert (torch.linalg.det(seq[:, 1:]) > torch.linalg.det(seq[:, :-1])).all()
    # the unrolled form used by the model equals the step-by-step recursion
    closed = ekf.position_covariance_closed_form(*ekf.q_from_cholesky(raw))
    assert torch.allclose(closed, seq, rtol=1e-4, atol=1e-6)


def test_model_covariances_are_spd_and_grow():
    tracks = tracks_from_frame(synthetic_agents(2), "r", "highway", 2)
    bt = batch_tensors(scenes_from_run(tracks).subset_scenes(np.arange(2)))
    with torch.no_grad():
        _, cov, _ = Predictor(TINY)(bt["raw"], bt["kind"], bt["nb"], bt["bandwidth"], bt["target"])
    ev = torch.linalg.eigvalsh(cov.double())
    assert (ev > 0).all()
    assert torch.allclose(cov, cov.transpose(-1, -2))
    tr = cov.diagonal(dim1=-2, dim2=-1).sum(-1)
    assert (tr[..., 1:] > tr[..., :-1]).all()


def test_double_integrator_kinematics():
    pos, vel = torch.zeros(1, 2), torch.tensor([[20.0, 0.0]])
    for _ in range(10):  # 2 s at 20 m/s, braking 1 m/s^2
        pos, vel = ekf.step_state(pos, vel, torch.tensor([[-1.0, 0.0]]))
    assert pos[0, 0].item() == pytest.approx(20 * 2 - 0.5 * 4, abs=1e-4)
    assert vel[0, 0].item() == pytest.approx(18.0)


# -- metrics on hand-made predictions ---------------------------------------------------
def _straight_truth(b=4):
    t = torch.arange(1, HORIZON + 1) * 0.2
    return torch.stack([10 * t, torch.zeros_like(t)], -1).expand(b, HORIZON, 2).clone()


def test_offset_by_one_metre_has_ade_fde_one():
    truth = _straight_truth()
    pos = (truth + torch.tensor([0.0, 1.0]))[:, None]  # 1 m to the side everywhere
    probs = torch.ones(truth.shape[0], 1)
    assert torch.allclose(metrics.ade(pos, probs, truth), torch.ones(4))
    assert torch.allclose(metrics.fde(pos, probs, truth), torch.ones(4))
    assert torch.allclose(metrics.apde(pos, probs, truth), torch.ones(4))
    # ahead by one point spacing (2 m): ADE 2, but APDE counts only the last point
    along = (truth + torch.tensor([2.0, 0.0]))[:, None]
    assert torch.allclose(metrics.ade(along, probs, truth), 2 * torch.ones(4))
    assert torch.allclose(metrics.apde(along, probs, truth), torch.full((4,), 2.0 / HORIZON))
    assert (metrics.fde(pos, probs, truth) > 2).sum() == 0


def test_most_probable_mode_and_min_over_modes():
    truth = _straight_truth(2)
    good = truth[:, None]
    bad = (truth + torch.tensor([0.0, 3.0]))[:, None]
    pos = torch.cat([bad, good], 1)
    probs = torch.tensor([[0.7, 0.3], [0.2, 0.8]])
    assert metrics.ade(pos, probs, truth).tolist() == pytest.approx([3.0, 0.0])
    assert metrics.min_ade(pos, truth).tolist() == pytest.approx([0.0, 0.0])
    assert metrics.min_fde(pos, truth).tolist() == pytest.approx([0.0, 0.0])
    per = metrics.per_target_metrics(pos, None, probs, truth)
    assert per["miss_rate"].tolist() == [1.0, 0.0]


def test_nll_and_calibration_of_a_known_gaussian():
    torch.manual_seed(3)
    b = 4000
    sigma = torch.tensor([0.5, 2.0])
    mean = torch.zeros(b, 1, HORIZON, 2)
    cov = torch.diag(sigma**2).expand(b, 1, HORIZON, 2, 2)
    truth = torch.randn(b, HORIZON, 2) * sigma
    probs = torch.ones(b, 1)
    per = metrics.per_target_metrics(mean, cov, probs, truth)
    expected = math.log(2 * math.pi) + math.log(0.5 * 2.0) + 1.0  # E[-log N] in 2-D
    assert float(per["anll"].mean()) == pytest.approx(expected, abs=0.03)
    assert float(per["in_1sigma"].mean()) == pytest.approx(metrics.NOMINAL_1SIGMA, abs=0.01)
    assert float(per["in_2sigma"].mean()) == pytest.approx(metrics.NOMINAL_2SIGMA, abs=0.01)
    # exact value at one point
    lp = gaussian_log_prob(torch.tensor([0.5, 0.0]), torch.zeros(2), torch.diag(sigma**2))
    assert float(lp) == pytest.approx(-0.5 - math.log(2 * math.pi * 1.0))
    # the mixture with equal modes equals the single Gaussian
    two = mixture_nll(mean.expand(b, 2, HORIZON, 2), cov.expand(b, 2, HORIZON, 2, 2),
                      torch.zeros(b, 2), truth)  # fmt: skip
    assert float(two) == pytest.approx(float(per["anll"].mean() * HORIZON), rel=1e-4)


# -- training --------------------------------------------------------------------------
def test_short_training_reduces_the_loss_and_is_deterministic(tiny_root, tmp_path):
    from risknet.predict.train import TrainConfig, train

    cfg = TrainConfig(epochs=4, warmup=0.0, batch_targets=64, lr=3e-3, train_seeds="1",
                      val_seeds="2", model=TINY, lane_dropout=0.0,
                      calibration_batches=6, calibration_every=3)  # fmt: skip
    card = train(tiny_root, tmp_path / "a.pt", cfg)
    losses = [h["train_loss"] for h in card["history"]]
    assert losses[-1] < losses[0]
    again = train(tiny_root, tmp_path / "b.pt", cfg)
    assert [h["train_loss"] for h in again["history"]] == losses
    # the calibration stage: validated at its start and every 3 batches, and the
    # state kept is the one closest to nominal there
    stage = card["calibration"]["stage"]
    assert [h["batch"] for h in stage] == [0, 3, 6]
    kept = min(stage, key=lambda h: h["deviation"])
    assert card["calibration"]["stage_batch_kept"] == kept["batch"]
    assert card["calibration"]["cov_scale"] == kept["cov_scale"]
    assert again["calibration"]["stage"] == stage
    model, baseline_cov, card2 = checkpoint.load(tmp_path / "a.pt")
    assert card2["training"]["train_seeds"] == "1"
    # the same weights, and the card describes the checkpoint's model (as calibrated)
    weights_b = checkpoint.load(tmp_path / "b.pt")[0].state_dict()
    assert all(torch.equal(v, weights_b[k]) for k, v in model.state_dict().items())
    assert card2["config"] == model.cfg.to_dict()
    assert baseline_cov.shape == (4, 2, HORIZON, 2, 2)
    # the loose EKF floors were for the first epochs only: the checkpoint keeps the
    # model's own, and the covariance scale fitted on the validation seeds
    assert (model.cfg.initial_vel_std, model.cfg.min_noise_std) == (
        TINY.initial_vel_std,
        TINY.min_noise_std,
    )
    assert model.cfg.cov_scale == card2["calibration"]["cov_scale"]
    assert 0.1 <= model.cfg.cov_scale <= 10.0


def test_a_deadline_before_any_selectable_epoch_keeps_the_last_epoch(tiny_root, monkeypatch):
    from risknet.predict import train as training

    # 4 epochs, only the last 2 selectable (tight floors); the deadline passes in epoch 2
    cfg = training.TrainConfig(epochs=4, warmup=0.0, batch_targets=64, train_seeds="1",
                               val_seeds="2", model=TINY, calibration_batches=0)  # fmt: skip
    rng = np.random.default_rng(0)
    data = training.load_training_data(tiny_root, cfg, rng)
    per_epoch = sum(1 for _ in training.iter_batches(data.train_set, cfg.batch_targets))
    monkeypatch.setattr(training.Schedule, "expired", lambda self: self.step >= per_epoch + 1)
    torch.manual_seed(0)
    model = Predictor(TINY)
    fit = training.fit_epochs(model, data, training.fit_baseline_covariance(data.train_set),
                              cfg, rng, deadline=0.0)  # fmt: skip
    assert fit.stopped_early and len(fit.history) == 2
    assert fit.best_epoch == 2  # the last one run, not the first


def test_seed_lists_never_let_training_runs_into_validation_or_evaluation(tiny_root, tmp_path):
    from risknet.predict.evaluate import evaluate_dataset
    from risknet.predict.train import TrainConfig, load_training_data, train

    rng = np.random.default_rng(0)
    # no validation seeds would mean "every run", the training runs too: refused
    with pytest.raises(ValueError, match="validation seeds"):
        load_training_data(tiny_root, TrainConfig(train_seeds="1", val_seeds=""), rng)
    # no training seeds: every run but the validation ones
    data = load_training_data(tiny_root, TrainConfig(train_seeds="", val_seeds="2"), rng)
    assert [r["seed"] for r in data.train_runs] == [1]
    assert [r["seed"] for r in data.val_runs] == [2]
    # validation seeds without runs: found before training
    with pytest.raises(ValueError, match="no validation samples"):
        load_training_data(tiny_root, TrainConfig(train_seeds="1", val_seeds="7"), rng)
    # a model trained that way has seen both seeds of this dataset: nothing is left
    # to evaluate on (the card's runs count as seen, not only its seed lists)
    cfg = TrainConfig(epochs=1, warmup=0.0, batch_targets=64, train_seeds="", val_seeds="2",
                      model=TINY, calibration_batches=0)  # fmt: skip
    train(tiny_root, tmp_path / "all.pt", cfg)
    with pytest.raises(ValueError, match="no evaluation samples"):
        evaluate_dataset(tmp_path / "all.pt", tiny_root)


def test_covariance_scale_brings_a_known_gaussian_to_nominal():
    """Errors drawn from N(0, 4 I), judged under N(0, I): the fitted scale is 4."""
    from risknet.predict.losses import mahalanobis_sq
    from risknet.predict.train import cov_scale_for

    g = torch.Generator().manual_seed(0)
    errors = 2.0 * torch.randn(20000, 2, generator=g)
    m2 = mahalanobis_sq(errors, torch.zeros(2), torch.eye(2))
    assert cov_scale_for(m2) == pytest.approx(4.0, rel=0.05)
    assert cov_scale_for(m2 / 4.0) == pytest.approx(1.0, rel=0.05)


def test_coverage_loss_is_near_zero_at_nominal_and_widens_narrow_ellipses():
    """Truth drawn from N(0, I): the soft shares are close to nominal under the true
    covariance; under a covariance s * I the gradient on s points back towards 1."""
    from risknet.predict.losses import coverage_loss

    g = torch.Generator().manual_seed(1)
    b = 4000
    truth = torch.randn(b, HORIZON, 2, generator=g)
    pos = torch.zeros(b, 2, HORIZON, 2)  # mode 1 is the most probable; mode 0 far away
    pos[:, 0] += 50.0
    logits = torch.tensor([[0.0, 1.0]]).expand(b, 2)
    nominal = (metrics.NOMINAL_1SIGMA, metrics.NOMINAL_2SIGMA)

    def loss_and_grad(scale):
        s = torch.tensor(scale, requires_grad=True)
        cov = (s * torch.eye(2)).expand(b, 2, HORIZON, 2, 2)
        loss = coverage_loss(pos, cov, logits, truth, nominal)
        loss.backward()
        return float(loss.detach()), float(s.grad)

    at_one, _ = loss_and_grad(1.0)
    assert at_one < 0.02**2
    narrow, g_narrow = loss_and_grad(0.3)
    wide, g_wide = loss_and_grad(3.0)
    assert narrow > 100 * at_one and wide > 100 * at_one
    assert g_narrow < 0 < g_wide  # descent widens the narrow one, narrows the wide one
    # the mean gets no gradient: coverage is not bought by moving the prediction
    pos.requires_grad_(True)
    fixed_cov = 0.3 * torch.eye(2).expand(b, 2, HORIZON, 2, 2)
    assert not coverage_loss(pos, fixed_cov, logits, truth, nominal).requires_grad


def test_split_is_by_seed(tiny_root):
    scenes, runs = load_scenes(tiny_root, {2})
    assert [r["seed"] for r in runs] == [2]
    _, rest = load_scenes(tiny_root, exclude_seeds={2})
    assert [r["seed"] for r in rest] == [1]


# -- checkpoint files ------------------------------------------------------------------
def test_damaged_or_foreign_checkpoint_is_one_line_exit_2(tmp_path, tiny_root, capsys):
    from bridge.cli import main

    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(checkpoint.shipped_path().read_bytes()[:5000])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    for path in (damaged, foreign, tmp_path / "missing.pt"):
        with pytest.raises(checkpoint.CheckpointError):
            checkpoint.load(path)
        assert main(["evaluate", "--model", str(path), "--data", str(tiny_root)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("risknet: error:") and "\n" not in err


def _altered_checkpoint(tmp_path, name, change):
    blob = torch.load(checkpoint.shipped_path(), map_location="cpu", weights_only=True)
    change(blob)
    path = tmp_path / f"{name}.pt"
    torch.save(blob, path)
    return path


ALTERATIONS = {
    # a checkpoint that loads but does not fit: it would fail at the first forecast
    # step (another horizon), label its times wrongly (another dt), or turn every
    # covariance negative definite while the determinants stay positive
    "horizon": lambda b: b["config"].update(horizon=20),
    "dt": lambda b: b["config"].update(dt=0.1),
    "cov_scale": lambda b: b["config"].update(cov_scale=-1.0),
    "baseline_shape": lambda b: b.update(baseline_cov=torch.zeros(3)),
    "baseline_nan": lambda b: b["baseline_cov"].fill_(float("nan")),
    "card_list": lambda b: b.update(card="[]"),
    "card_training": lambda b: b.update(card='{"training": "x"}'),
}


@pytest.mark.parametrize("name", sorted(ALTERATIONS))
def test_checkpoint_that_does_not_fit_is_refused_in_one_line(name, tmp_path, tiny_root, capsys):
    from bridge.cli import main

    path = _altered_checkpoint(tmp_path, name, ALTERATIONS[name])
    with pytest.raises(checkpoint.CheckpointError, match=str(path.name)):
        checkpoint.load(path)
    assert main(["evaluate", "--model", str(path), "--data", str(tiny_root)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("risknet: error:") and "\n" not in err


def test_the_unaltered_copy_loads(tmp_path):
    # the control of the test above: its round trip through torch.save changes nothing
    path = _altered_checkpoint(tmp_path, "same", lambda b: None)
    model, cov, card = checkpoint.load(path)
    assert model.cfg == checkpoint.load()[0].cfg and card["test"]["seeds"] == "15-17"


# -- the shipped checkpoint ------------------------------------------------------------
def test_shipped_checkpoint_beats_constant_velocity_on_the_fixed_test_set():
    from risknet.predict.evaluate import predict_scenes, tables
    from tests.predict_testset import load_testset

    torch.set_num_threads(1)
    model, baseline_cov, card = checkpoint.load()
    assert card["test"]["seeds"] == "15-17"
    scenes = load_testset()
    result = tables(predict_scenes(model, scenes), baseline_cov)
    ov = result["overall"]
    assert ov["model"]["n"] > 200
    assert ov["model"]["fde"] < 0.9 * ov["constant_velocity"]["fde"]
    assert ov["model"]["ade"] < ov["constant_velocity"]["ade"]
    assert ov["model"]["anll"] < ov["constant_velocity"]["anll"]


def test_api_predicts_every_agent_of_a_step_in_the_world_frame():
    from bridge.benchmarks.predict import synthetic_frames
    from risknet.predict import TrajectoryPredictor

    predictor = TrajectoryPredictor.load()
    frames = synthetic_frames(agents=30, steps=30, dt=0.1)  # 0.1 s frames: every other one used
    out = predictor.predict(frames, family="highway")
    n, lm = 30, predictor.modes
    assert out.positions.shape == (n, lm, HORIZON, 2)
    assert out.covariances.shape == (n, lm, HORIZON, 2, 2)
    assert np.allclose(out.probabilities.sum(1), 1.0)
    assert (np.linalg.eigvalsh(out.covariances) > 0).all()
    # constant-speed traffic: the most probable mode ends near the constant-velocity point
    last = frames[-1]
    best = out.probabilities.argmax(1)
    end = out.positions[np.arange(n), best, -1]
    cv_end = np.stack([last.x + 5 * last.vx, last.y + 5 * last.vy], -1)
    assert np.median(np.linalg.norm(end - cv_end, axis=1)) < 5.0


def test_latency_benchmark_reports_the_200_agent_figure():
    from bridge.benchmarks.predict import predict_latency

    t0 = time.perf_counter()
    res = predict_latency(repeats=3)
    wall_ms = 1000 * (time.perf_counter() - t0)
    assert res["agents"] == 200 and res["repeats"] == 3 and res["horizon_steps"] == 25
    assert 0 < res["predict_ms_min"] <= res["predict_ms_200_agents"] <= res["predict_ms_p90"]
    # the three timed predictions lie inside the call (with two warm-ups and the load)
    assert 3 * res["predict_ms_200_agents"] < wall_ms


def test_evaluate_json_shape(tiny_root, capsys):
    import json

    from bridge.cli import main

    assert main(["evaluate", "--data", str(tiny_root), "--seeds", "1-2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("overall", "per_family", "event_windows"):
        assert key in out
    overall = out["overall"]
    n = overall["model"]["n"]
    assert n > 0 and "highway" in out["per_family"]
    for name in ("model", "constant_velocity", "constant_acceleration"):
        row = overall[name]
        assert row["n"] == n  # every method on the same targets
        # best of the modes is no worse than the most probable mode
        assert 0 <= row["min_ade"] <= row["ade"] and 0 <= row["min_fde"] <= row["fde"]
        assert 0 <= row["miss_rate"] <= 1 and 0 <= row["in_1sigma"] <= row["in_2sigma"] <= 1
        assert all(math.isfinite(row[k]) for k in ("apde", "anll", "fnll"))
    for name in ("constant_velocity", "constant_acceleration"):  # one mode each
        assert overall[name]["min_ade"] == overall[name]["ade"]
    # the synthetic cars accelerate: constant acceleration beats constant velocity
    ca, cv = overall["constant_acceleration"], overall["constant_velocity"]
    assert ca["ade"] < cv["ade"] and ca["fde"] < cv["fde"]
