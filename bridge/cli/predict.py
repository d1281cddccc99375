"""``risknet train`` and ``risknet evaluate``: argument definitions and the commands.

``bridge.cli`` registers these; errors in user input print one line on
stderr and return exit code 2 (a missing, damaged or foreign checkpoint, a folder
that is not a dataset, a bad seed list).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bridge.cli.common import EXIT_USAGE, UserError, check_writable_file, make_console


def _error(message: str) -> int:
    print(f"risknet: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    from risknet.predict.config import TrainConfig

    d = TrainConfig()
    p.add_argument("--data", required=True, help="dataset root (as written by 'risknet run')")
    p.add_argument("--out", required=True, metavar="FILE", help="checkpoint to write (.pt)")
    p.add_argument(
        "--epochs", type=int, default=d.epochs, help=f"passes over the data ({d.epochs})"
    )
    p.add_argument("--seed", type=int, default=d.seed, help="seed of initialisation and shuffling")
    p.add_argument(
        "--train-seeds", default=d.train_seeds, help=f"run seeds to train on ({d.train_seeds})"
    )
    p.add_argument(
        "--val-seeds", default=d.val_seeds, help=f"run seeds for validation ({d.val_seeds})"
    )
    p.add_argument("--batch-targets", type=int, default=d.batch_targets, help="targets per batch")
    p.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate")
    p.add_argument("--max-minutes", type=float, default=None, help="stop training after this")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads (default 1)")
    p.add_argument("--modes", type=int, default=d.model.modes, help="number of modes L")
    p.add_argument(
        "--calibration-batches",
        type=int,
        default=d.calibration_batches,
        metavar="N",
        help=f"batches of the calibration stage after the epochs, 0 = none "
        f"({d.calibration_batches})",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from risknet.predict.dataset import DatasetError, parse_seeds
    from risknet.predict.model import ModelConfig
    from risknet.predict.train import TrainConfig, train

    if args.epochs <= 0 or args.batch_targets <= 0 or args.modes <= 0 or args.threads <= 0:
        return _error("--epochs, --batch-targets, --modes and --threads must be positive")
    if args.calibration_batches < 0:
        return _error(f"--calibration-batches {args.calibration_batches}: must be 0 or more")
    try:
        parse_seeds(args.train_seeds), parse_seeds(args.val_seeds)
    except DatasetError as exc:
        return _error(str(exc))
    if not Path(args.data, "agents").is_dir():
        return _error(f"--data {args.data}: no agents/ folder (expected a risknet dataset root)")
    try:  # before the training, not after it: the model would be lost
        check_writable_file(Path(args.out))
    except UserError as exc:
        return _error(str(exc))
    cfg = TrainConfig(
        epochs=args.epochs,
        seed=args.seed,
        batch_targets=args.batch_targets,
        lr=args.lr,
        max_minutes=args.max_minutes,
        threads=args.threads,
        train_seeds=args.train_seeds,
        val_seeds=args.val_seeds,
        calibration_batches=args.calibration_batches,
        model=ModelConfig(modes=args.modes),
    )
    console = make_console(sys.stderr)
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("loss {task.fields[loss]:.2f}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, disable=args.no_progress) as bar:
        load = bar.add_task("loading runs", total=None, loss=0.0)
        task = bar.add_task("training", total=None, loss=0.0, visible=False)

        def on_load(k, n, run_id):
            bar.update(load, completed=k, total=n, description=f"loading {run_id}")

        def on_batch(step, total, loss):
            bar.update(task, completed=step, total=total, loss=loss, visible=True)

        def on_epoch(r):
            v = r.val
            bar.console.print(
                f"epoch {r.epoch} ({r.phase}, {r.seconds:.0f} s): train loss {r.train_loss:.2f} | "
                f"val ADE {v['ade']:.2f} m, FDE {v['fde']:.2f} m (CV {v['cv_fde']:.2f}), "
                f"minFDE {v['min_fde']:.2f} m, ANLL {v['anll']:.2f}, FNLL {v['fnll']:.2f}, "
                f"in 1/2 sigma {v['in_1sigma']:.0%}/{v['in_2sigma']:.0%}"
            )

        try:
            card = train(
                args.data, args.out, cfg, on_batch=on_batch, on_epoch=on_epoch, on_load=on_load
            )
        except (DatasetError, ValueError) as exc:
            return _error(str(exc))
    t = card["training"]
    print(
        f"wrote {args.out}: {card['parameters']:,} parameters, best epoch {t['best_epoch']} of "
        f"{t['epochs_run']}, {t['wall_time_s']:.0f} s; "
        f"{card['data']['train']['targets']:,} training targets from "
        f"{len(card['data']['train_runs'])} runs"
    )
    return 0


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model", default=None, metavar="FILE", help="checkpoint (default: the shipped one)"
    )
    p.add_argument("--data", required=True, help="dataset root")
    p.add_argument(
        "--seeds",
        default=None,
        help="run seeds to evaluate, e.g. 15-17 (default: every run whose seed the "
        "checkpoint did not train or validate on)",
    )
    p.add_argument("--json", action="store_true", help="print the tables as one JSON object")
    p.add_argument("--batch-targets", type=int, default=512, help="targets per forward pass")
    p.set_defaults(func=cmd_evaluate)


def _fmt(v, pct=False):
    if v is None or (isinstance(v, float) and v != v):
        return "-"
    return f"{v:.1%}" if pct else f"{v:.2f}"


def print_tables(result: dict, stream=None) -> None:
    from rich.table import Table

    console = make_console(stream or sys.stdout, width=160)
    cols = (
        "ade",
        "fde",
        "apde",
        "anll",
        "fnll",
        "miss_rate",
        "min_ade",
        "min_fde",
        "in_1sigma",
        "in_2sigma",
    )
    heads = (
        "ADE m",
        "FDE m",
        "APDE m",
        "ANLL",
        "FNLL",
        "miss",
        "minADE",
        "minFDE",
        "in 1s",
        "in 2s",
    )

    def table(title, block):
        t = Table(title=title, title_justify="left")
        t.add_column("predictor")
        t.add_column("n", justify="right")
        for h in heads:
            t.add_column(h, justify="right")
        for name, m in block.items():
            t.add_row(
                name,
                f"{m['n']:,}",
                *[_fmt(m.get(c), pct=c in ("miss_rate", "in_1sigma", "in_2sigma")) for c in cols],
            )
        console.print(t)

    table("Overall (held-out seeds)", result["overall"])
    for fam, block in result["per_family"].items():
        table(f"{fam}", block)
    if result["event_windows"]["model"]["n"]:
        table("Event windows (actor of a fired event, trigger to end)", result["event_windows"])
    else:
        console.print("Event windows: no fired events in the evaluated runs")
    console.print(
        "Calibration nominal: 39.3 % in the 1-sigma ellipse, 86.5 % in 2-sigma; "
        "CV/CA Gaussians use error covariances fitted on the training split."
    )
    for key, check in result.get("targets", {}).items():
        console.print(f"target {key}: {'met' if check['ok'] else 'MISSED'} ({check['value']})")
    if result.get("seen_seeds_evaluated"):
        console.print(
            f"[bold]warning[/bold]: seeds {result['seen_seeds_evaluated']} were used in training"
        )


def cmd_evaluate(args: argparse.Namespace) -> int:
    from risknet.predict.checkpoint import CheckpointError
    from risknet.predict.dataset import DatasetError
    from risknet.predict.evaluate import evaluate_dataset

    if args.batch_targets <= 0:
        return _error("--batch-targets must be positive")
    try:
        result, _, _ = evaluate_dataset(args.model, args.data, args.seeds, args.batch_targets)
    except CheckpointError as exc:
        return _error(str(exc))
    except (DatasetError, ValueError) as exc:
        return _error(str(exc))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_tables(result)
    return 0
