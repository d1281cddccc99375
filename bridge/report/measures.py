"""Which measures a report ranks, their direction, and the two threshold sets.

Every measure is turned into one *risk score* per pair and step, oriented so
that a larger score is more dangerous: the column's value where the registry
says higher is riskier (``risknet.measures.COLUMNS``), its negation where lower
is riskier, and ``-inf`` where the value is undefined (NaN: ``ttc``, ``thw``
and ``drac`` off follower/leader pairs), so an undefined value never alarms.
A threshold is kept in the measure's own unit; its score-space twin is
``threshold_score``. ``rss`` is the one derived measure: the larger of the two
RSS margins, below zero exactly when both are (the RSS violation).

The conventional thresholds (set (a) of docs/evaluation.md) are the literature's
values where there is one; the others (the field, DRF, ...) take the
equal-false-alarm value, which needs the control runs and is filled in later.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bridge.report.errors import ReportError

RSS = "rss"
RSS_COLUMNS = ("rss_lon_margin", "rss_lat_margin")

#: the reference of the equal-false-alarm set: ttc_2d <= 3 s
REFERENCE_MEASURE = "ttc_2d"
REFERENCE_THRESHOLD_S = 3.0

#: the measures a report ranks unless --measures says otherwise
DEFAULT_MEASURES = ("field", "drf", "ttc", "ttc_2d", "thw", "drac", RSS)

#: the largest float32 below zero: "margin <= this" is "margin < 0" for float32 margins
BELOW_ZERO = float(np.nextafter(np.float32(0.0), np.float32(-1.0)))

#: set (a): the literature's thresholds, in each measure's unit
CONVENTIONAL = {"ttc": 3.0, "ttc_2d": 3.0, "thw": 1.0, "drac": 3.0, RSS: BELOW_ZERO}


@dataclass(frozen=True)
class ReportMeasure:
    name: str
    unit: str
    higher_is_riskier: bool
    columns: tuple[str, ...]  # the pairs columns it reads

    def threshold_score(self, threshold: float) -> float:
        """A threshold in the measure's unit as a risk-score threshold (alarm: score >=)."""
        return float(threshold) if self.higher_is_riskier else -float(threshold)

    def threshold_value(self, score: float) -> float:
        """The inverse of :meth:`threshold_score`."""
        return float(score) if self.higher_is_riskier else -float(score)


def registered_measures() -> dict[str, ReportMeasure]:
    """Every registered column with a direction, and ``rss``."""
    from risknet.measures import COLUMNS

    out = {
        name: ReportMeasure(name, c.unit, bool(c.higher_is_riskier), (name,))
        for name, c in COLUMNS.items()
        if c.higher_is_riskier is not None
    }
    if all(c in COLUMNS for c in RSS_COLUMNS):
        out[RSS] = ReportMeasure(RSS, "m", False, RSS_COLUMNS)
    return out


def resolve_measures(
    names: list[str] | None, available_columns: set[str] | None = None
) -> list[ReportMeasure]:
    """The report's measures, in the given order; the reference ``ttc_2d`` is always
    among them. Raises ReportError for an unknown one, or (given the dataset's pairs
    columns) one the dataset lacks."""
    from risknet.measures import COLUMNS

    known = registered_measures()
    chosen: list[str] = []
    for name in [*(names or DEFAULT_MEASURES), REFERENCE_MEASURE]:
        if name in COLUMNS and name not in known:
            raise ReportError(
                f"--measures: {name!r} has no direction (a part of a measure, not a ranking)"
            )
        if name not in known:
            raise ReportError(
                f"--measures: unknown measure {name!r}; known: {', '.join(sorted(known))}"
            )
        if available_columns is not None:
            missing = [c for c in known[name].columns if c not in available_columns]
            if missing:
                raise ReportError(
                    f"--measures: {name!r} needs the pairs column {missing[0]!r}, "
                    "which this dataset does not have"
                )
        if name not in chosen:
            chosen.append(name)
    return [known[name] for name in chosen]


def risk_scores(columns: dict[str, np.ndarray], measure: ReportMeasure) -> np.ndarray:
    """The measure's risk score per row (float64; larger = more dangerous; NaN -> -inf)."""
    if measure.name == RSS and measure.columns == RSS_COLUMNS:
        value = np.fmax(*(np.asarray(columns[c], np.float64) for c in RSS_COLUMNS))
    else:
        value = np.asarray(columns[measure.columns[0]], np.float64)
    score = value if measure.higher_is_riskier else -value
    return np.where(np.isnan(score), -np.inf, score)


def load_thresholds(path: str | Path, measures: list[ReportMeasure]) -> dict[str, float]:
    """A ``--thresholds`` file: ``MEASURE = VALUE`` lines (TOML) that replace or add
    conventional thresholds, in each measure's unit. Raises ReportError."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ReportError(f"--thresholds {path}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ReportError(f"--thresholds {path}: not valid TOML ({exc})") from None
    names = {m.name for m in measures}
    out: dict[str, float] = {}
    for key, value in data.items():
        if key not in names:
            raise ReportError(
                f"--thresholds {path}: {key!r} is not a measure of this report "
                f"({', '.join(sorted(names))})"
            )
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ReportError(
                f"--thresholds {path}: {key} must be a number, got {type(value).__name__}"
            )
        if not math.isfinite(value):
            raise ReportError(f"--thresholds {path}: {key} must be finite, got {value}")
        out[key] = float(value)
    return out
