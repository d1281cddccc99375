"""The small fixed test set of the predictor tests (tests/data/predictor_testset.npz).

Scenes from the held-out seeds (15-17) of tools/predictor-campaign.toml: per
run, a few scenes spread over the run, plus every event-window scene of one
event actor. Rebuild it with ``python tests/predict_testset.py DATA_ROOT``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

PATH = Path(__file__).with_name("data") / "predictor_testset.npz"
ARRAYS = ("raw", "kind", "neighbours", "bandwidth", "family", "node_start", "target_node",
          "future", "target_scene", "event", "regular", "scene_time")  # fmt: skip


def load_testset(path: Path = PATH):
    from risknet.predict.dataset import SceneSet

    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in ARRAYS}
        runs = [str(r) for r in z["scene_run"]]
    return SceneSet(**arrays, scene_run=runs)


def build_testset(root: str, path: Path = PATH, scenes_per_run: int = 2) -> None:
    from risknet.predict.dataset import concat_scenesets, load_scenes

    scenes, _ = load_scenes(root, {15, 16, 17})
    picked = []
    runs = np.array(scenes.scene_run)
    for run in sorted(set(scenes.scene_run)):
        idx = np.flatnonzero(runs == run)
        counts = np.bincount(scenes.target_scene, minlength=scenes.n_scenes)[idx]
        regular = idx[[bool(scenes.regular[scenes.target_scene == s].any()) for s in idx]]
        take = regular[np.linspace(0, len(regular) - 1, scenes_per_run).astype(int)]
        picked.append(scenes.subset_scenes(take))
        ev = idx[[bool(scenes.event[scenes.target_scene == s].any()) and counts[k] > 0
                  for k, s in enumerate(idx)]]  # fmt: skip
        if ev.size:
            sub = scenes.subset_scenes(ev[:: max(1, ev.size // 4)][:4])
            picked.append(sub.subset_targets(sub.event))
    small = concat_scenesets(picked)
    # scenes carry only the nodes they need; float16 would lose cm on 2 km roads
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path, **{k: getattr(small, k) for k in ARRAYS}, scene_run=np.array(small.scene_run)
    )


if __name__ == "__main__":
    build_testset(sys.argv[1])
    print(PATH, PATH.stat().st_size, "bytes")
