"""The one error type of this part: bad input, named by file and line or column."""

from __future__ import annotations

from pathlib import Path


class RecordingError(ValueError):
    """A recording (or an export request) that cannot be used, in one line that names
    the file and, where there is one, the line or the column."""


def line_of(path: Path, row: int) -> int:
    """The line number (from 1) of data row ``row`` (from 0; -1: the header) of the CSV at
    ``path`` as pandas reads it (``bridge.recordings.csvfiles.read_table``): the first
    line that is not blank is the header, and blank lines, which pandas skips, are
    counted. The file is read again, for an error message only. A quoted field holding a
    line break (which the recordings do not have) would put the line named before the
    real one."""
    seen = -1  # the header
    try:
        with open(path, encoding="utf-8-sig", errors="replace", newline="") as f:
            for number, line in enumerate(f, 1):
                if not line.strip():
                    continue
                if seen == row:
                    return number
                seen += 1
    except OSError:
        pass
    return row + 2  # no blank lines: the header, then one line per row
