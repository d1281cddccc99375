"""The report's user error."""

from __future__ import annotations


class ReportError(ValueError):
    """Bad input to a report (not a dataset, nothing to compare, an unknown measure, a
    malformed thresholds file); the message is one line."""
