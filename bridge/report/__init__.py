"""``risknet report``: how early each risk measure warns of the injected events, and how
often it cries wolf on the control runs (docs/evaluation.md).

``build_report`` reads a dataset of event runs and their control runs one run
at a time (``collect``), computes the numbers (``summary``), draws the
figures (``figures``) and writes ``report.md``, ``report.json`` and
``figures/*.png``. It prints nothing: progress goes to a callback.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa

from bridge.report.errors import ReportError
from bridge.store.layout import INPUTS_DIR, RUNS_FILE, TABLES, unwritable_dir

__all__ = ["ReportError", "ReportResult", "build_report"]


@dataclass
class ReportResult:
    data: dict  # report.json
    out_dir: Path
    report_md: Path
    report_json: Path
    figures: list[Path] = field(default_factory=list)
    runs_read: int = 0


def _figures(out_dir: Path, s, c) -> dict[str, str]:
    from bridge.report import figures as fg
    from bridge.report.summary import CONVENTIONAL_SET, EQUAL_FAR

    folder = out_dir / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    made: dict[str, str] = {}
    by_name = {m.name: m for m in c.measures}
    equal = s.thresholds[EQUAL_FAR]
    scores = {m: by_name[m].threshold_score(v) for m, v in equal.items()}
    for kind, trace in s.representative.items():
        name = f"event_{kind}"
        title = (f"{kind}: {trace.run_id} {trace.event_id} ({trace.actor} / {trace.target}), "
                 "equal-FAR thresholds")  # fmt: skip
        fg.event_figure(folder / f"{name}.png", trace, equal, scores, title)
        made[name] = f"figures/{name}.png"
    if s.kinds:
        aucs = {k: {m: s.data["per_kind"][k][m]["auc"] for m in s.measures} for k in s.kinds}
        fg.roc_figure(folder / "roc.png", s.roc, aucs, s.measures)
        fg.lead_time_figure(folder / "lead_times.png", s.lead_times[EQUAL_FAR], s.measures)
        made["roc"], made["lead_times"] = "figures/roc.png", "figures/lead_times.png"
    rates = {
        "(a) conventional": {
            m: e["false_alarms_per_h"] for m, e in s.data[CONVENTIONAL_SET]["overall"].items()
        },
        "(b) equal FAR": {m: e["false_alarms_per_h"] for m, e in s.data["overall"].items()},
    }
    fg.false_alarm_figure(folder / "false_alarms.png", rates, s.measures)
    made["false_alarms"] = "figures/false_alarms.png"
    if c.heatmap is not None:
        fg.heatmap_figure(folder / "field_heatmap.png", c.heatmap)
        made["field_heatmap"] = "figures/field_heatmap.png"
    if c.conflicts is not None and not c.conflicts.empty:
        fg.conflict_figure(folder / "conflicts.png", c.conflicts)
        made["conflicts"] = "figures/conflicts.png"
    return made


@contextlib.contextmanager
def _reading(root):
    """A file of the dataset that cannot be read (one in a table that is no part file) is
    a ReportError of one line, not a traceback."""
    try:
        yield
    except (OSError, pa.ArrowException) as exc:
        raise ReportError(f"{root}: cannot read it ({' '.join(str(exc).split())})") from None


def _inside_a_table(root: Path, out_dir: Path) -> str | None:
    """Why ``out_dir`` must not hold a report: it lies in one of the dataset's tables
    (a folder of ``scenario=`` partitions, ``_inputs``, ``runs.parquet``), where its
    files would be read as part files by the next reader."""
    try:
        inside = out_dir.resolve().relative_to(root.resolve())
    except ValueError:
        return None
    if not inside.parts:
        return None
    top = root / inside.parts[0]
    if top.name in (INPUTS_DIR, RUNS_FILE, *TABLES) or (
        top.is_dir() and any(top.glob("scenario=*"))
    ):
        return f"it lies inside the dataset's table {top.name}/; write the report elsewhere"
    return None


def build_report(
    root: str | Path,
    out_dir: str | Path | None = None,
    measures: list[str] | None = None,
    thresholds_file: str | Path | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    command: str = "risknet report",
) -> ReportResult:
    """Write the report of dataset ``root`` into ``out_dir`` (default ROOT/report).

    ``measures``: measure names (default ``DEFAULT_MEASURES``; ``ttc_2d``, the
    reference, is always added); ``thresholds_file``: a TOML file of
    conventional thresholds ``MEASURE = VALUE``; ``progress(done, total,
    run_id)`` after each run read. Raises ReportError for bad input."""
    from bridge.report.collect import collect
    from bridge.report.dataset import open_dataset
    from bridge.report.markdown import render
    from bridge.report.measures import (
        REFERENCE_MEASURE,
        REFERENCE_THRESHOLD_S,
        load_thresholds,
        resolve_measures,
    )
    from bridge.report.summary import conventional_thresholds, summarise

    chosen = resolve_measures(measures)  # names and the file first: no reading needed
    overrides = load_thresholds(thresholds_file, chosen) if thresholds_file else {}
    with _reading(root):
        d = open_dataset(root)
    chosen = resolve_measures(measures, d.pair_columns)
    names = [m.name for m in chosen]
    fixed = {(m, v) for m, v in conventional_thresholds(names, overrides).items() if v is not None}
    fixed.add((REFERENCE_MEASURE, REFERENCE_THRESHOLD_S))
    out_dir = Path(out_dir) if out_dir is not None else Path(root) / "report"
    problem = unwritable_dir(out_dir) or _inside_a_table(Path(root), out_dir)
    if problem is not None:  # checked now, made once there is something to write
        raise ReportError(f"--out {out_dir}: {problem}")
    with _reading(root):
        c = collect(d, chosen, sorted(fixed), progress)
    if not c.traces:
        skipped = sum(c.skipped.values())
        raise ReportError(f"{root}: no event fired in its {len(d.event_runs)} event runs "
                          f"({skipped} skipped)")  # fmt: skip
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"--out {out_dir}: cannot create it ({exc.strerror})") from None
    s = summarise(c, overrides)
    figures = _figures(out_dir, s, c)
    from importlib.metadata import PackageNotFoundError, version

    try:
        risknet_version = version("risknet")
    except PackageNotFoundError:
        risknet_version = "(not installed)"
    about = {
        "root": str(root),
        "control_hours": f"{c.control_hours:.2f}",
        "when": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "version": risknet_version,
        "command": command,
        "units": {m.name: m.unit for m in chosen},
        "directions": {m.name: "higher" if m.higher_is_riskier else "lower" for m in chosen},
    }
    report_md = out_dir / "report.md"
    report_md.write_text(render(s, c.conflicts, figures, about))
    report_json = out_dir / "report.json"
    report_json.write_text(json.dumps(s.data, indent=2, allow_nan=False) + "\n")
    return ReportResult(
        data=s.data,
        out_dir=out_dir,
        report_md=report_md,
        report_json=report_json,
        figures=[out_dir / p for p in figures.values()],
        runs_read=len(d.event_runs) + len(d.control_runs),
    )
