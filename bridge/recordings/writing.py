"""Writing export files so that no reader sees half of one, and no export half of its
files: temporary names, then a rename of each once all are written."""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from bridge.recordings.errors import RecordingError

#: enough digits that a float64 read back equals the stored value within float32
FLOAT_FORMAT = "%.12g"


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


def _write_csv_to(table: pd.DataFrame, tmp: Path) -> None:
    floats = [c for c in table.columns if table[c].dtype.kind == "f"]
    table = table.assign(**{c: _float_text(table[c].to_numpy()) for c in floats})
    table.to_csv(tmp, index=False)


def _float_text(values: np.ndarray) -> np.ndarray:
    """Floats as text that always reads back as a float ("25.0", not "25": readers such
    as polars type a column by its first rows), without "-0"."""
    text = np.char.mod(FLOAT_FORMAT, values + 0.0)
    plain = ~(np.char.find(text, ".") >= 0) & ~(np.char.find(text, "e") >= 0)
    plain &= np.isfinite(values)
    return np.where(plain, np.char.add(text, ".0"), text)


def _write_background_to(tmp: Path) -> None:
    """A plain grey image: lxd-io wants a background per recording (it only shows it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.imsave(tmp, np.full((40, 400, 3), 0.5), format="png")


def write_all(writers: dict[Path, Callable[[Path], None]]) -> list[Path]:
    """Each ``path`` written by its ``writer(temporary path)``, all or none: the files
    appear by rename once every one is written, and a failure (a full disk, a file in
    the way) removes what this call wrote and raises RecordingError naming the path.
    A half-written recording would also block a retry (an export replaces nothing)."""
    temporaries: list[Path] = []
    placed: list[Path] = []
    path = next(iter(writers), Path("."))
    try:
        for path, write in writers.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            temporaries.append(_temporary(path))
            write(temporaries[-1])
        for path, tmp in zip(writers, temporaries, strict=True):
            os.replace(tmp, path)
            placed.append(path)
    except OSError as exc:
        for leftover in (*temporaries, *placed):
            with contextlib.suppress(OSError):
                leftover.unlink()
        reason = exc.strerror or type(exc).__name__
        raise RecordingError(f"{path}: cannot write it ({reason})") from None
    return list(writers)


def write_bytes(data: bytes, path: Path) -> Path:
    return write_all({Path(path): lambda tmp: tmp.write_bytes(data)})[0]


def write_recording(tables: dict, out: Path, recording: int, background: str) -> list[Path]:
    """One exported recording in the leveLXData layout: ``data/NN_tracks.csv``,
    ``NN_tracksMeta.csv``, ``NN_recordingMeta.csv``, our ``NN_risknetIds.csv`` (the
    numeric ids back to the run's agent ids) and ``NN_<background>.png``."""
    data = Path(out) / "data"
    writers: dict[Path, Callable[[Path], None]] = {
        data / f"{recording:02d}_{name}.csv": functools.partial(_write_csv_to, tables[name])
        for name in ("tracks", "tracksMeta", "recordingMeta", "risknetIds")
    }
    writers[data / f"{recording:02d}_{background}.png"] = _write_background_to
    return write_all(writers)
