"""Writing export files so that no reader sees half of one: a temp name, then a rename."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

#: enough digits that a float64 read back equals the stored value within float32
FLOAT_FORMAT = "%.12g"


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


def write_csv(table: pd.DataFrame, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    floats = [c for c in table.columns if table[c].dtype.kind == "f"]
    table = table.assign(**{c: _float_text(table[c].to_numpy()) for c in floats})
    table.to_csv(tmp, index=False)
    os.replace(tmp, path)
    return path


def _float_text(values: np.ndarray) -> np.ndarray:
    """Floats as text that always reads back as a float ("25.0", not "25": readers such
    as polars type a column by its first rows), without "-0"."""
    text = np.char.mod(FLOAT_FORMAT, values + 0.0)
    plain = ~(np.char.find(text, ".") >= 0) & ~(np.char.find(text, "e") >= 0)
    plain &= np.isfinite(values)
    return np.where(plain, np.char.add(text, ".0"), text)


def write_background(path: Path) -> Path:
    """A plain grey image: lxd-io wants a background per recording (it only shows it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    plt.imsave(tmp, np.full((40, 400, 3), 0.5))
    os.replace(tmp, path)
    return path


def write_bytes(data: bytes, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def write_recording(tables: dict, out: Path, recording: int, background: str) -> list[Path]:
    """One exported recording in the leveLXData layout: ``data/NN_tracks.csv``,
    ``NN_tracksMeta.csv``, ``NN_recordingMeta.csv``, our ``NN_risknetIds.csv`` (the
    numeric ids back to the run's agent ids) and ``NN_<background>.png``."""
    data = Path(out) / "data"
    written = [
        write_csv(tables[name], data / f"{recording:02d}_{name}.csv")
        for name in ("tracks", "tracksMeta", "recordingMeta", "risknetIds")
    ]
    written.append(write_background(data / f"{recording:02d}_{background}.png"))
    return written
