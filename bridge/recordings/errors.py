"""The one error type of this part: bad input, named by file and line or column."""

from __future__ import annotations


class RecordingError(ValueError):
    """A recording (or an export request) that cannot be used, in one line that names
    the file and, where there is one, the line or the column."""
