"""Finding a recording's three CSV files, and reading them strictly.

A recording ``NN`` is ``NN_tracks.csv``, ``NN_tracksMeta.csv`` and
``NN_recordingMeta.csv``. They are found in ``PATH/data/`` (the layout that
lxd-io's ``Dataset(PATH)`` reads), in ``PATH/`` itself, or next to a
``PATH`` that names one of the three files.

Every problem is one :class:`RecordingError` line naming the file and the line
(1 = the header) or the column: a missing or misnamed column, a field that is
not a number, a truncated or overlong row.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bridge.recordings.errors import RecordingError, line_of

SUFFIXES = {
    "tracks": "_tracks.csv",
    "tracksMeta": "_tracksMeta.csv",
    "recordingMeta": "_recordingMeta.csv",
}
_NAME = re.compile(r"^(\d+)_(tracks|tracksMeta|recordingMeta)\.csv$")
MAX_WHOLE = 2**53  # the largest id or frame number read (see _numbers)


@dataclass(frozen=True)
class RecordingFiles:
    recording: int
    tracks: Path
    tracks_meta: Path
    recording_meta: Path


def _folder_and_wanted(path: Path, recording: int | None) -> tuple[Path, int | None]:
    if path.is_file():
        match = _NAME.match(path.name)
        if match is None:
            raise RecordingError(
                f"{path}: not a recording file (expected NN_tracks.csv, NN_tracksMeta.csv "
                "or NN_recordingMeta.csv)"
            )
        named = int(match.group(1))
        if recording is not None and recording != named:
            raise RecordingError(f"{path}: is recording {named}, not --recording {recording}")
        return path.parent, named
    if not path.is_dir():
        raise RecordingError(f"{path}: no such file or folder")
    # data/ as the datasets ship it, unless the files lie in the folder itself
    if (path / "data").is_dir() and (
        any((path / "data").glob("*_tracks.csv")) or not any(path.glob("*_tracks.csv"))
    ):
        return path / "data", recording
    return path, recording


def find_recording(path: str | Path, recording: int | None = None) -> RecordingFiles:
    """The files of one recording under ``path`` (see the module docstring)."""
    folder, wanted = _folder_and_wanted(Path(path), recording)
    found: dict[int, dict[str, Path]] = {}
    for entry in sorted(folder.iterdir()):
        match = _NAME.match(entry.name)
        if match and entry.is_file():
            found.setdefault(int(match.group(1)), {})[match.group(2)] = entry
    if not found:
        raise RecordingError(
            f"{folder}: no recording files (expected NN_tracks.csv, NN_tracksMeta.csv, "
            "NN_recordingMeta.csv here or in data/)"
        )
    if wanted is None:
        if len(found) > 1:
            listed = ", ".join(f"{n:02d}" for n in sorted(found))
            raise RecordingError(
                f"{folder}: holds recordings {listed}; choose one with --recording"
            )
        wanted = next(iter(found))
    if wanted not in found:
        listed = ", ".join(f"{n:02d}" for n in sorted(found))
        raise RecordingError(f"{folder}: no recording {wanted} (it holds {listed})")
    files = found[wanted]
    for key, suffix in SUFFIXES.items():
        if key not in files:
            raise RecordingError(f"{folder / f'{wanted:02d}{suffix}'}: missing")
    return RecordingFiles(wanted, files["tracks"], files["tracksMeta"], files["recordingMeta"])


def read_table(
    path: Path,
    numeric: Sequence[str],
    text: Sequence[str] = (),
    optional_numeric: Sequence[str] = (),
    whole: Sequence[str] = (),
) -> pd.DataFrame:
    """The CSV at ``path`` with the ``numeric`` columns as float64 (every field a
    number; those named in ``whole``, ids and frame numbers, whole numbers), the
    ``text`` columns as strings ("" where empty); other columns are kept as read."""
    text_cols = {name: str for name in text}
    try:
        table = pd.read_csv(path, dtype=text_cols, keep_default_na=False, na_values=[""])
    except pd.errors.EmptyDataError:
        raise RecordingError(f"{path}: empty file (expected a header line)") from None
    except pd.errors.ParserError as exc:
        raise RecordingError(f"{path}: {_parser_message(exc)}") from None
    except UnicodeDecodeError as exc:
        raise RecordingError(f"{path}: not a text file ({exc.reason})") from None
    missing = [name for name in (*numeric, *text) if name not in table.columns]
    if missing:
        header = ",".join(map(str, table.columns))
        if len(header) > 120:
            header = header[:117] + "..."
        line = line_of(path, -1)  # the header: the first line that is not blank
        raise RecordingError(
            f"{path}, line {line}: no column {missing[0]!r} (the header is {header})"
        )
    for name in (*numeric, *(c for c in optional_numeric if c in table.columns)):
        table[name] = _numbers(path, table, name, name in whole)
    for name in text:  # may be empty: exiD's lanelet lists, highD's lane markings
        table[name] = table[name].fillna("")
    return table


def _numbers(path: Path, table: pd.DataFrame, name: str, whole: bool) -> np.ndarray:
    column = table[name]
    values = pd.to_numeric(column, errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(values)  # "inf" parses as a number, but no road user is there
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raw = column.iloc[row]
        if pd.isna(raw):
            raise RecordingError(
                f"{path}, line {line_of(path, row)}: column {name!r} is empty (a truncated row?)"
            )
        raise RecordingError(
            f"{path}, line {line_of(path, row)}: column {name!r} is not a finite number: "
            f"{str(raw)!r}"
        )
    if whole:  # an id or a frame number: 1.5 would be cut to 1 without a word
        broken = np.flatnonzero(values != np.round(values))
        if broken.size:
            row = int(broken[0])
            raise RecordingError(
                f"{path}, line {line_of(path, row)}: column {name!r} is not a whole number: "
                f"{str(column.iloc[row])!r}"
            )
        # ids and frames index arrays and build int64 keys: one below -1 (the drone
        # datasets' "none"), or past 2^53 (where a float64 no longer holds every whole
        # number), would wrap or collide silently
        outside = np.flatnonzero((values < -1) | (values > MAX_WHOLE))
        if outside.size:
            row = int(outside[0])
            raise RecordingError(
                f"{path}, line {line_of(path, row)}: column {name!r} must be from -1 to 2^53: "
                f"{str(column.iloc[row])!r}"
            )
    return values


#: [Hz] the frame rates a recording may have: the drone datasets record at 25 Hz;
#: below 1 Hz nothing moves smoothly enough to score, and a rate near 0 would make
#: the steps' times astronomically far apart (the encounters' PET search never ends)
FRAME_RATE_RANGE_HZ = (1.0, 1000.0)


def checked_frame_rate(path: Path, value: float) -> float:
    """recordingMeta's ``frameRate``, refused (naming the file) outside the range."""
    lo, hi = FRAME_RATE_RANGE_HZ
    if not lo <= value <= hi:
        raise RecordingError(f"{path}, line 2: frameRate {value:g} Hz is outside {lo:g}-{hi:g} Hz")
    return value


def _parser_message(exc: Exception) -> str:
    text = str(exc).strip().splitlines()[-1]
    match = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", text)
    if match:
        want, line, saw = match.groups()
        return f"line {line}: {saw} fields where the header has {want}"
    return text


def meta_rows(files: RecordingFiles, tracks: pd.DataFrame, meta: pd.DataFrame, column: str):
    """The tracksMeta row of every tracks row, joined on the id ``column`` (highD ``id``,
    the drone datasets ``trackId``). Refuses an id twice in tracksMeta and a track that
    tracksMeta does not know, naming the line."""
    meta_ids = meta[column].to_numpy(dtype=np.int64)
    ids = tracks[column].to_numpy(dtype=np.int64)
    order = np.argsort(meta_ids, kind="stable")
    sorted_ids = meta_ids[order]
    twice = np.flatnonzero(np.diff(sorted_ids) == 0)
    if twice.size:
        first, again = sorted((int(order[twice[0]]), int(order[twice[0] + 1])))
        raise RecordingError(
            f"{files.tracks_meta}, line {line_of(files.tracks_meta, again)}: {column} "
            f"{int(sorted_ids[twice[0]])} appears twice (also on line "
            f"{line_of(files.tracks_meta, first)})"
        )
    pos = np.clip(np.searchsorted(sorted_ids, ids), 0, max(meta_ids.size - 1, 0))
    row = order[pos] if meta_ids.size else np.zeros_like(ids)
    unknown = np.flatnonzero(meta_ids[row] != ids) if meta_ids.size else np.arange(ids.size)
    if unknown.size:
        raise RecordingError(
            f"{files.tracks}, line {line_of(files.tracks, int(unknown[0]))}: {column} "
            f"{int(ids[unknown[0]])} is not in {files.tracks_meta.name}"
        )
    return row


def one_row(path: Path, numeric: Sequence[str], text: Sequence[str] = ()) -> dict:
    """The single data row of a recordingMeta file, as a dict."""
    table = read_table(path, numeric, text)
    if len(table) != 1:
        raise RecordingError(f"{path}: expected one data row, found {len(table)}")
    return table.iloc[0].to_dict()
