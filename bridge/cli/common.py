"""What every command shares: the user-error type, the parser, consoles, argument types."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Sequence
from pathlib import Path

EXIT_USAGE = 2


class UserError(Exception):
    """Bad input from the user: reported as one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not usage + error
        raise UserError(f"{message} (see '{self.prog} --help')")


def terminal():
    """A stream on the real stderr that stays there while SUMO's output is redirected."""
    return os.fdopen(os.dup(2), "w", buffering=1)


def make_console(stream=None, width: int = 140):
    """A rich console on ``stream`` (default: the real stderr, which stays there while
    SUMO's output is redirected); progress goes to stderr, results to stdout."""
    from rich.console import Console

    stream = stream or terminal()
    # Off a terminal (CI logs, pipes) rich would squeeze tables into 80 columns.
    return Console(file=stream, highlight=False, width=None if stream.isatty() else width)


def parse_params(items: Sequence[str]) -> dict[str, str]:
    params: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--param expects KEY=VALUE, got {item!r}")
        params[key.strip()] = value.strip()
    return params


def check_writable_dir(path: Path) -> None:
    """Refuse an output folder that cannot be created or written; leaves nothing behind."""
    from bridge.store.layout import unwritable_dir

    problem = unwritable_dir(path)
    if problem is not None:
        raise UserError(f"--out {path}: {problem}")


def check_writable_file(path: Path, option: str = "--out") -> None:
    """Refuse an output file that could not be written (a folder of that name, or a
    folder above it that cannot be created or written), before the work that makes it."""
    from bridge.store.layout import unwritable_dir

    if path.is_dir():
        raise UserError(f"{option} {path}: is a folder; give a file name")
    problem = unwritable_dir(path.parent)
    if problem is not None:
        raise UserError(f"{option} {path}: {problem}")


def positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0 (nan or inf would never expire)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer > 0 (also used by the campaign command)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value
