"""Held-out evaluation: the model against constant velocity and constant acceleration.

The tables (``evaluate``) follow the MTP-GO definitions of docs/references.md (see
``metrics.py``): overall, per family, and on event windows (the actor of a
fired event, at every 5 Hz prediction time from the event's trigger to its end).
The overall and per-family rows use the regular 1 s sampling grid only, so the
extra event-window scenes do not weigh twice.

The baselines get a Gaussian too: a zero-mean error covariance per family and
horizon step, fitted on the *training* split (``fit_baseline_covariance``) and
stored in the checkpoint; that is the "constant-velocity Gaussian with a fitted
growing covariance" the targets compare ANLL/FNLL against.
"""

from __future__ import annotations

import numpy as np
import torch

from risknet.predict import metrics
from risknet.predict.dataset import FAMILY_NAMES, HORIZON, SceneSet
from risknet.predict.model import Predictor, baseline_predictions, batch_tensors

BASELINES = ("constant_velocity", "constant_acceleration")


def iter_batches(scenes: SceneSet, batch_targets: int, order: np.ndarray | None = None):
    """Groups of whole scenes holding about ``batch_targets`` targets each."""
    counts = np.bincount(scenes.target_scene, minlength=scenes.n_scenes)
    order = np.arange(scenes.n_scenes) if order is None else order
    group, n = [], 0
    for s in order:
        if counts[s] == 0:
            continue
        group.append(int(s))
        n += int(counts[s])
        if n >= batch_targets:
            yield np.array(group)
            group, n = [], 0
    if group:
        yield np.array(group)


def baseline_errors(scenes: SceneSet, batch_targets: int = 4096):
    """CV and CA errors ``[B, 2, H, 2]`` (target frame) and the target families ``[B]``."""
    errs, fams = [], []
    for group in iter_batches(scenes, batch_targets):
        batch = scenes.subset_scenes(group)
        bt = batch_tensors(batch)
        cv, ca = baseline_predictions(bt["raw"], bt["target"])
        errs.append(torch.stack([bt["future"] - cv, bt["future"] - ca], 1))
        fams.append(torch.from_numpy(batch.target_family()))
    return torch.cat(errs), torch.cat(fams)


def fit_baseline_covariance(scenes: SceneSet) -> torch.Tensor:
    """``[families + 1, 2, H, 2, 2]``: E[e e^T] of the CV / CA errors per family and step;
    the last row pools all families (used for families absent from training)."""
    err, fam = baseline_errors(scenes)
    n_f = len(FAMILY_NAMES)
    out = torch.zeros(n_f + 1, 2, HORIZON, 2, 2)
    outer = err[..., :, None] * err[..., None, :]  # [B, 2, H, 2, 2]
    pooled = outer.mean(0)
    for f in range(n_f):
        sel = fam == f
        out[f] = outer[sel].mean(0) if sel.sum() > 50 else pooled
    out[n_f] = pooled
    out += 1e-4 * torch.eye(2)  # exact-zero errors at rest would make it singular
    return out


@torch.inference_mode()
def predict_scenes(model: Predictor, scenes: SceneSet, batch_targets: int = 512):
    """Model and baseline predictions for every target, in target frames, in target order."""
    model.eval()
    keys = ("pos", "cov", "probs", "future", "cv", "ca", "family", "event", "regular", "index")
    out: dict[str, list] = {k: [] for k in keys}
    # targets are grouped by scene; remember where each came from
    target_ids = np.arange(scenes.n_targets)
    for group in iter_batches(scenes, batch_targets):
        batch = scenes.subset_scenes(group)
        sel = np.isin(scenes.target_scene, group)
        bt = batch_tensors(batch)
        pos, cov, logits = model(bt["raw"], bt["kind"], bt["nb"], bt["bandwidth"], bt["target"])
        cv, ca = baseline_predictions(bt["raw"], bt["target"])
        out["pos"].append(pos)
        out["cov"].append(cov)
        out["probs"].append(torch.softmax(logits, -1))
        out["future"].append(bt["future"])
        out["cv"].append(cv)
        out["ca"].append(ca)
        out["family"].append(torch.from_numpy(batch.target_family()))
        out["event"].append(torch.from_numpy(batch.event))
        out["regular"].append(torch.from_numpy(batch.regular))
        # subset_scenes keeps scene order; within a scene, the original target order
        orig = target_ids[sel]
        order = np.argsort(scenes.target_scene[sel], kind="stable")
        out["index"].append(torch.from_numpy(orig[order]))
    return {k: torch.cat(v) for k, v in out.items()}


def per_target_tables(pred: dict, baseline_cov: torch.Tensor) -> dict[str, dict[str, torch.Tensor]]:
    """Per-target metrics of the model and both baselines."""
    fam = pred["family"].clamp(max=baseline_cov.shape[0] - 1)
    out = {
        "model": metrics.per_target_metrics(pred["pos"], pred["cov"], pred["probs"], pred["future"])
    }
    ones = torch.ones(fam.shape[0], 1)
    for k, name in enumerate(BASELINES):
        p = pred["cv" if k == 0 else "ca"][:, None]
        cov = baseline_cov[fam, k][:, None]
        out[name] = metrics.per_target_metrics(p, cov, ones, pred["future"])
    return out


def tables(pred: dict, baseline_cov: torch.Tensor) -> dict:
    """The JSON object of ``risknet evaluate --json``."""
    per = per_target_tables(pred, baseline_cov)
    regular = pred["regular"]

    def block(mask):
        return {name: metrics.summarise(values, mask) for name, values in per.items()}

    result = {
        "overall": block(regular),
        "per_family": {
            name: block(regular & (pred["family"] == i))
            for i, name in enumerate(FAMILY_NAMES)
            if bool((regular & (pred["family"] == i)).any())
        },
        "event_windows": block(pred["event"]),
        "nominal_calibration": {
            "in_1sigma": metrics.NOMINAL_1SIGMA,
            "in_2sigma": metrics.NOMINAL_2SIGMA,
        },
    }
    return result


def targets_check(result: dict) -> dict:
    """The predictor's accuracy targets, checked on a result of ``tables``: FDE at
    least 30 % below constant velocity (overall and on event windows), ANLL and FNLL
    below the constant-velocity Gaussian, 1- and 2-sigma shares within 10 points of
    nominal."""
    out = {}
    for where in ("overall", "event_windows"):
        block = result.get(where, {})
        m, cv = block.get("model", {}), block.get("constant_velocity", {})
        if m.get("n"):
            gain = 1.0 - m["fde"] / cv["fde"]
            out[f"fde_30pct_below_cv_{where}"] = {"value": gain, "ok": gain >= 0.30}
    m, cv = result["overall"]["model"], result["overall"]["constant_velocity"]
    out["anll_below_cv_gaussian"] = {"value": [m["anll"], cv["anll"]], "ok": m["anll"] < cv["anll"]}
    out["fnll_below_cv_gaussian"] = {"value": [m["fnll"], cv["fnll"]], "ok": m["fnll"] < cv["fnll"]}
    c1 = m["in_1sigma"] - metrics.NOMINAL_1SIGMA
    c2 = m["in_2sigma"] - metrics.NOMINAL_2SIGMA
    out["calibration_within_10_points"] = {
        "value": [c1, c2],
        "ok": abs(c1) <= 0.1 and abs(c2) <= 0.1,
    }
    return out


def evaluate_dataset(model_path, data_dir, seeds: str | None = None, batch_targets: int = 512):
    """Load, predict and tabulate; returns ``(result, card, runs)``."""
    from risknet.predict import checkpoint
    from risknet.predict.dataset import list_runs, load_scenes, parse_seeds

    torch.set_num_threads(1)
    model, baseline_cov, card = checkpoint.load(model_path)
    chosen = parse_seeds(seeds)
    seen = set()
    for key in ("train_seeds", "val_seeds"):
        seen |= parse_seeds(card.get("training", {}).get(key)) or set()
    # and the seeds of the runs it names (a card trained on "every run but the
    # validation seeds" has no training seed list)
    data = card.get("data", {})
    trained = set(data.get("train_runs", []) if isinstance(data, dict) else [])
    trained |= set(data.get("val_runs", []) if isinstance(data, dict) else [])
    seen |= {r["seed"] for r in list_runs(data_dir) if r["run_id"] in trained}
    scenes, runs = load_scenes(data_dir, chosen, exclude_seeds=None if chosen else seen)
    if scenes.n_targets == 0:
        raise ValueError(f"{data_dir}: no evaluation samples (held-out seeds: none found)")
    result = tables(predict_scenes(model, scenes, batch_targets), baseline_cov)
    result["targets"] = targets_check(result)
    result["runs"] = [r["run_id"] for r in runs]
    overlap = sorted({r["seed"] for r in runs} & seen)
    result["seen_seeds_evaluated"] = overlap
    return result, card, runs
