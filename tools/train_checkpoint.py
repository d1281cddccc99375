"""Reproduce the shipped predictor checkpoint and its card.

    nice -n 10 python tools/train_checkpoint.py [--data risknet-predictor-data]

1. the data: ``risknet campaign tools/predictor-campaign.toml`` (skipped when the
   dataset root already holds the campaign's runs; ``--no-campaign`` never runs it);
2. training: ``risknet.predict.train`` with the configuration below (seeds 1-12,
   validation 13-14, two threads, seed 0, 10 epochs and the calibration stage; half an
   hour or more on the 2-core machine, see docs/performance.md);
3. the held-out evaluation on seeds 15-17 (never seen in training or selection);
4. writes ``risknet/predict/checkpoints/predictor.pt`` and ``predictor.json``
   (the card: campaign, seeds, epochs, wall time, test metrics).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bridge.cli.predict import print_tables  # noqa: E402
from risknet.predict.evaluate import evaluate_dataset  # noqa: E402
from risknet.predict.forecast import BASELINE_COV_NAME, save_baseline_covariances  # noqa: E402
from risknet.predict.model import ModelConfig  # noqa: E402
from risknet.predict.train import TrainConfig, train  # noqa: E402

CAMPAIGN = ROOT / "tools" / "predictor-campaign.toml"
OUT_DIR = ROOT / "risknet" / "predict" / "checkpoints"
TEST_SEEDS = "15-17"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="risknet-predictor-data")  # the campaign's own out
    ap.add_argument("--out", default=str(OUT_DIR / "predictor.pt"))
    # A cap makes the learning-rate schedule time-aware (train.py), hence not bit-for-bit
    # reproducible; without one the same data and seed give the same checkpoint.
    ap.add_argument("--max-minutes", type=float, default=None)
    ap.add_argument("--epochs", type=int, default=10)
    # torch threads: the result depends on the count (float sums split differently),
    # so the card records it; 2 uses both cores of the 2-core machine (1.35x faster)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-campaign", action="store_true")
    args = ap.parse_args()
    data = Path(args.data)
    if not args.no_campaign:
        subprocess.run(
            [sys.executable, "-m", "bridge.cli", "campaign", str(CAMPAIGN), "--out", str(data)],
            check=True,
        )
    cfg = TrainConfig(
        epochs=args.epochs,
        seed=0,
        threads=args.threads,
        max_minutes=args.max_minutes,
        train_seeds="1-12",
        val_seeds="13-14",
        model=ModelConfig(),
    )
    t0 = time.time()

    def on_epoch(r):
        print(
            f"epoch {r.epoch} ({r.phase}, {r.seconds:.0f} s): loss {r.train_loss:.2f} val {r.val}",
            flush=True,
        )

    def on_batch(step, total, loss):
        if step % 100 == 0:
            print(f"  batch {step}/{total} loss {loss:.2f} ({time.time() - t0:.0f} s)", flush=True)

    card = train(data, args.out, cfg, on_batch=on_batch, on_epoch=on_epoch)
    result, _, runs = evaluate_dataset(args.out, data, TEST_SEEDS)
    print_tables(result)
    card["campaign"] = "tools/predictor-campaign.toml"
    card["test"] = {"seeds": TEST_SEEDS, "runs": [r["run_id"] for r in runs], "metrics": result}
    card_path = Path(args.out).with_suffix(".json")
    card_path.write_text(json.dumps(card, indent=2))
    # keep the card inside the checkpoint in step with the JSON beside it
    from risknet.predict import checkpoint

    model, baseline_cov, _ = checkpoint.load(args.out)
    checkpoint.save(args.out, model, baseline_cov, card)
    cov_path = Path(args.out).with_name(BASELINE_COV_NAME)
    save_baseline_covariances(cov_path, baseline_cov.numpy())  # the torch-free cv / ca forecasts
    print(f"wrote {args.out}, {card_path} and {cov_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
