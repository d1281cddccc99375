"""The report's figures (matplotlib, PNG). Each function draws one figure into a file.

Figures are built on ``matplotlib.figure.Figure`` and written with the Agg
renderer, without pyplot: no global state, no display needed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from bridge.report.collect import CONFLICT_TTC_S, EventTrace, Heatmap
from bridge.store.encounters import CONFLICT_TYPES

DPI = 110


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")


def _colours(measures: list[str]) -> dict[str, tuple]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {m: cmap(k % 10) for k, m in enumerate(measures)}


def _grid(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return max(1, math.ceil(n / cols)), max(cols, 1)


def normalised(score: np.ndarray, threshold_score: float, threshold: float) -> np.ndarray:
    """A risk score relative to its threshold: 1 at the threshold, above 1 in alarm.

    value / threshold where higher is riskier, 2 - value / threshold where lower
    is riskier (both for a positive threshold); 1 + (score - threshold) in the
    measure's unit for a threshold at zero (RSS). Undefined values are NaN."""
    scale = abs(threshold) if abs(threshold) > 1e-9 else 1.0
    out = 1.0 + (np.asarray(score, np.float64) - threshold_score) / scale
    return np.where(np.isfinite(out), out, np.nan)


def event_figure(path: Path, trace: EventTrace, thresholds: dict, scores: dict, title: str):
    """Every measure of one event's actor-target pair against time (0 = conflict)."""
    fig = _figure(9, 4.2)
    ax = fig.add_subplot()
    colours = _colours(list(thresholds))
    t = trace.time - trace.conflict_time
    for m, threshold in thresholds.items():
        y = np.clip(normalised(trace.risk[m], scores[m], threshold), -1.0, 3.0)
        ax.plot(t, y, label=m, color=colours[m], lw=1.4)
    ax.axhline(1.0, color="black", lw=0.8, ls=":")
    for when, label in ((trace.start_time, "start"), (trace.conflict_time, "conflict"),
                        (trace.end_time, "end")):  # fmt: skip
        ax.axvline(when - trace.conflict_time, color="grey", lw=1.0, ls="--")
        ax.text(when - trace.conflict_time, 3.02, label, ha="center", va="bottom", fontsize=8)
    ax.axvspan(trace.start_time - 1.0 - trace.conflict_time, 0.0, color="orange", alpha=0.08,
               label="detection window")  # fmt: skip
    ax.set_xlabel("time relative to the conflict [s]")
    ax.set_ylabel("value / threshold (1 = alarm)")
    ax.set_ylim(-1.05, 3.3)
    ax.set_title(title, fontsize=10)
    fig.legend(loc="outside lower center", fontsize=8, ncol=len(thresholds) + 1)
    fig.savefig(path)


def roc_figure(path: Path, roc: dict, aucs: dict, measures: list[str]) -> None:
    kinds = sorted(roc)
    rows, cols = _grid(len(kinds))
    fig = _figure(4.0 * cols, 3.6 * rows)
    colours = _colours(measures)
    for k, kind in enumerate(kinds):
        ax = fig.add_subplot(rows, cols, k + 1)
        for m in measures:
            fpr, tpr = roc[kind][m]
            auc = aucs[kind][m]
            label = f"{m} ({auc:.2f})" if auc is not None else m
            ax.plot(fpr, tpr, color=colours[m], lw=1.2, label=label)
        ax.plot([0, 1], [0, 1], color="grey", lw=0.6, ls=":")
        ax.set_title(kind, fontsize=10)
        ax.set_xlabel("false-positive rate")
        ax.set_ylabel("true-positive rate")
        ax.legend(fontsize=7, loc="lower right", title="AUC", title_fontsize=7)
    fig.savefig(path)


def lead_time_figure(path: Path, leads: dict, measures: list[str]) -> None:
    """Box plots of the lead times [s] of the detected events, per kind and measure."""
    kinds = sorted(leads)
    rows, cols = _grid(len(kinds))
    fig = _figure(4.2 * cols, 3.4 * rows)
    colours = _colours(measures)
    for k, kind in enumerate(kinds):
        ax = fig.add_subplot(rows, cols, k + 1)
        data = [leads[kind][m] or [np.nan] for m in measures]
        box = ax.boxplot(data, patch_artist=True, widths=0.6)
        for patch, m in zip(box["boxes"], measures, strict=True):
            patch.set_facecolor(colours[m])
            patch.set_alpha(0.6)
        ax.set_xticks(range(1, len(measures) + 1), measures, rotation=45, fontsize=8)
        ax.set_ylabel("lead time [s]")
        ax.set_title(kind, fontsize=10)
    fig.savefig(path)


def false_alarm_figure(path: Path, rates: dict[str, dict[str, float | None]], measures) -> None:
    """False alarms per hour per measure, for each threshold set (bars side by side)."""
    fig = _figure(1.0 + 0.9 * len(measures), 3.8)
    ax = fig.add_subplot()
    x = np.arange(len(measures))
    width = 0.8 / max(len(rates), 1)
    for k, (label, per_measure) in enumerate(rates.items()):
        heights = [per_measure.get(m) or 0.0 for m in measures]
        bars = ax.bar(x + (k - (len(rates) - 1) / 2) * width, heights, width, label=label)
        ax.bar_label(bars, fmt="%.0f", fontsize=7)
    ax.set_xticks(x, measures, rotation=45, fontsize=8)
    ax.set_ylabel("false alarms per simulated hour")
    ax.legend(fontsize=8)
    fig.savefig(path)


def heatmap_figure(path: Path, heat: Heatmap) -> None:
    """Where the field concentrates: its sum at pair midpoints over one run."""
    from matplotlib.colors import LogNorm

    width = heat.x_edges[-1] - heat.x_edges[0]
    height = heat.y_edges[-1] - heat.y_edges[0]
    aspect = max(height / max(width, 1.0), 0.12)
    fig = _figure(10, min(max(10 * aspect, 2.4), 9))
    ax = fig.add_subplot()
    extent = (heat.x_edges[0], heat.x_edges[-1], heat.y_edges[0], heat.y_edges[-1])
    road = np.where(heat.presence.T > 0, 1.0, np.nan)
    ax.imshow(road, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=4, aspect="auto")
    field = np.where(heat.field_sum.T > 0, heat.field_sum.T, np.nan)
    if np.isfinite(field).any():
        lo = np.nanpercentile(field, 5)
        image = ax.imshow(field, origin="lower", extent=extent, cmap="inferno_r", aspect="auto",
                          norm=LogNorm(vmin=max(lo, 1e-6), vmax=np.nanmax(field)))  # fmt: skip
        fig.colorbar(image, ax=ax, label="sum of the field over the run [N]")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"field at pair midpoints: {heat.scenario} run {heat.run_id}", fontsize=10)
    fig.savefig(path)


def conflict_figure(path: Path, conflicts: pd.DataFrame) -> None:
    """Histograms of min TTC, min 2-D TTC and PET of the conflicts, by conflict type."""
    fig = _figure(12, 3.6)
    columns = (("min_ttc", "minimum TTC [s]"), ("min_ttc_2d", "minimum 2-D TTC [s]"),
               ("pet", "PET [s]"))  # fmt: skip
    types = [*CONFLICT_TYPES, None]
    for k, (column, label) in enumerate(columns):
        ax = fig.add_subplot(1, 3, k + 1)
        values = pd.to_numeric(conflicts[column], errors="coerce")
        finite = values[np.isfinite(values)]
        if finite.empty:
            ax.set_title(f"{label}: none", fontsize=10)
            continue
        top = 10.0 if column == "pet" else CONFLICT_TTC_S
        bins = np.linspace(0.0, top, 21)
        data, names = [], []
        for kind in types:
            same = (
                conflicts.conflict_type.isna() if kind is None else conflicts.conflict_type == kind
            )
            part = values[same & np.isfinite(values)]
            if not part.empty:
                data.append(part.to_numpy())
                names.append(kind or "unknown")
        ax.hist(data, bins=bins, stacked=True, label=names)
        ax.set_xlabel(label)
        ax.set_ylabel("conflicts")
        ax.legend(fontsize=8)
    fig.savefig(path)
