"""``risknet riskmap``: the forecast risk of one ego at one moment of a stored run, drawn
like the paper's Fig. 11 (the scene, every agent's modes with 1-sigma ellipses, the
ego's risk map as a heat layer), or as JSON."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

from bridge.cli.common import UserError, check_writable_file
from bridge.sim.spec import FORECAST_MODELS, ForecastError

if TYPE_CHECKING:  # numpy is imported where it is used: the parser stays light
    import numpy as np

MIN_CELL_M, MAX_CELL_M = 0.05, 100.0  # --cell: the map's grid [m]


def add_riskmap_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", help="dataset root (as written by 'risknet run')")
    p.add_argument("--run", required=True, metavar="RUN_ID", help="the run (see runs.parquet)")
    p.add_argument(
        "--time", required=True, type=float, metavar="T", help="simulated time, a multiple of 0.2"
    )
    p.add_argument("--ego", metavar="ID", help="the ego (default: the agent with the highest R_i)")
    p.add_argument(
        "--out", metavar="FIG.png", help="where to write the figure (default riskmap.png)"
    )
    p.add_argument("--json", action="store_true", help="print R_i and the map's integral as JSON")
    p.add_argument(
        "--forecast-model",
        choices=FORECAST_MODELS,
        default=None,
        help="the forecast model (default: the run's own, else learned)",
    )
    p.add_argument("--forecast-checkpoint", metavar="FILE.pt")
    p.add_argument(
        "--cell", type=float, default=0.5, metavar="M", help="grid cell [m], 0.05-100 (0.5)"
    )


def cmd_riskmap(args: argparse.Namespace) -> int:
    import numpy as np

    from bridge.sim.riskmap import RiskMapError, moment
    from risknet.probabilistic import risk_map

    # a grid of centimetre cells over a scene runs to billions of cells
    if not MIN_CELL_M <= args.cell <= MAX_CELL_M:
        raise UserError(
            f"--cell expects a size from {MIN_CELL_M:g} to {MAX_CELL_M:g} m, got {args.cell:g}"
        )
    out = Path(args.out or "riskmap.png")
    if not args.json:
        if not out.parent.is_dir():
            raise UserError(f"--out {out}: {out.parent} is not a folder")
        check_writable_file(out)
    try:
        m = moment(args.data, args.run, args.time, args.forecast_model, args.forecast_checkpoint)
        ego = m.ego_row(args.ego)
    except (RiskMapError, ForecastError) as exc:
        raise UserError(str(exc)) from None
    try:
        grid = risk_map(m.frame, m.pairs, m.forecast, ego, m.engine.field, m.engine.forecast,
                        cell_m=args.cell)  # fmt: skip
    except ValueError as exc:  # a map too large to compute at that --cell
        raise UserError(f"--cell {args.cell:g}: {exc}") from None
    mine = np.flatnonzero(m.pairs.i == ego)
    pair_risk = m.risk["risk_forecast"][mine]
    # pairs, none of them forecast (too little history yet): R_i is undefined, not 0;
    # an ego without pairs has a risk of 0
    forecast = mine.size == 0 or bool(np.isfinite(pair_risk).any())
    r_i = float(m.risk["agent_risk_forecast"][ego]) if forecast else None
    others = {
        str(m.frame.agent_id[m.pairs.j[k]]): float(v) if math.isfinite(v) else None
        for k, v in zip(mine, pair_risk.tolist(), strict=True)
    }
    summary = {
        "run": m.run_id,
        "time": m.frame.time,
        "ego": str(m.frame.agent_id[ego]),
        "model": m.model,
        "risk_forecast": r_i,  # R_i, eq. (30)
        "grid_integral": grid.total(),
        "relative_difference": abs(grid.total() - r_i) / r_i if r_i else None,
        "grid": {"cell_m": args.cell, "nx": len(grid.x_m), "ny": len(grid.y_m)},
        "pairs": dict(sorted(others.items(), key=lambda kv: -(kv[1] or 0.0))),
    }
    if args.json:
        print(json.dumps(summary, indent=2, allow_nan=False))
        return 0
    draw(m, ego, grid, out)
    shown = "undefined (no pair forecast yet)" if r_i is None else f"{r_i:.4g}"
    print(f"riskmap: {summary['ego']} at t = {m.frame.time:g} s: R_i {shown}, "
          f"map integral {grid.total():.4g} -> {out}")  # fmt: skip
    return 0


def _box(x, y, heading, length, width) -> np.ndarray:
    import numpy as np

    c, s = np.cos(heading), np.sin(heading)
    local = np.array([(1, 1), (-1, 1), (-1, -1), (1, -1), (1, 1)]) * (length / 2, width / 2)
    return np.array([x, y]) + local @ np.array([[c, s], [-s, c]])


def _ellipse(mean, cov, points: int = 40) -> np.ndarray:
    import numpy as np

    values, vectors = np.linalg.eigh(cov)
    angle = np.linspace(0, 2 * np.pi, points)
    circle = np.stack([np.cos(angle), np.sin(angle)], -1)
    return mean + (circle * np.sqrt(np.maximum(values, 0))) @ vectors.T


def draw(m, ego: int, grid, out: Path) -> None:
    """The scene, the modes of the ego's partners with 1-sigma ellipses every second,
    and the ego's risk map as a heat layer (transparent where it is negligible)."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame, fc = m.frame, m.forecast
    partners = set(m.pairs.j[m.pairs.i == ego].tolist())
    x0, x1, y0, y1 = grid.x_m[0], grid.x_m[-1], grid.y_m[0], grid.y_m[-1]
    ratio = (y1 - y0) / max(x1 - x0, 1e-9)
    fig, ax = plt.subplots(figsize=(12, float(np.clip(12 * ratio, 3.0, 9.0))), dpi=120)
    density = np.ma.masked_less(grid.density, 1e-3 * grid.density.max())
    heat = ax.imshow(density, origin="lower", extent=(x0, x1, y0, y1), cmap="plasma",
                     alpha=0.85, aspect="auto", interpolation="nearest")  # fmt: skip
    fig.colorbar(heat, ax=ax, shrink=0.8, label="forecast risk density [per m^2]")
    for row, k in enumerate(fc.index.tolist()):
        if k not in partners:
            continue
        for mode in range(fc.modes):
            mean, weight = fc.mean[row, mode], float(fc.prob[row, mode])
            ax.plot(mean[:, 0], mean[:, 1], color="tab:cyan", lw=0.5 + 2 * weight, alpha=0.8)
            for step in range(4, fc.steps, 5):  # every second
                e = _ellipse(mean[step], fc.cov[row, mode, step])
                ax.plot(e[:, 0], e[:, 1], color="tab:cyan", lw=0.6, alpha=0.3 + 0.6 * weight)
    for k in range(frame.n):
        b = _box(frame.x[k], frame.y[k], frame.heading[k], frame.length[k], frame.width[k])
        color = "tab:red" if k == ego else ("0.15" if k in partners else "0.6")
        ax.fill(b[:, 0], b[:, 1], color=color, alpha=0.95)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]" + (" (not to the x scale)" if ratio < 0.25 else ""))
    r_i = m.risk["agent_risk_forecast"][ego]
    ax.set_title(f"{m.run_id}: forecast risk of {frame.agent_id[ego]} (red) at t = "
                 f"{frame.time:g} s; R_i = {r_i:.3g}, map integral {grid.total():.3g}; "
                 "its partners dark, their modes and 1-sigma ellipses every second",
                 fontsize=8)  # fmt: skip
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
