"""Stopping a command or a run by signal: SIGTERM taken as Ctrl-C, and a run's wrap-up
that a second interrupt must not cut short. Light to import (the command line's start
imports it)."""

from __future__ import annotations

import contextlib
import signal
import threading


def raise_interrupt(signum, frame) -> None:
    """A signal handler: the signal stops the main thread as Ctrl-C does."""
    raise KeyboardInterrupt


@contextlib.contextmanager
def terminate_as_interrupt():
    """SIGTERM (what timeout, docker stop and batch schedulers send) ends a command as
    Ctrl-C does: a run records itself 'interrupted' with its tables closed, instead of
    dying with its row 'running' and its last steps lost; exit code 130. Only in the
    main thread, where Python can take signals."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def interrupts_held():
    """Hold SIGINT (and SIGTERM, where :func:`terminate_as_interrupt` made it an interrupt)
    back for the ``with`` block, then raise the KeyboardInterrupt it would have raised.
    A run's wrap-up (closing its files, its final row) must not be cut short by a second
    interrupt: its row would stay 'running', and a Parquet writer's thread, half
    started, kept the process from exiting (a campaign worker whose parent was killed
    met both: bridge/campaign/workers.py). Outside the main thread, where Python runs
    signal handlers, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    held = {
        signum: signal.getsignal(signum)
        for signum in (signal.SIGINT, signal.SIGTERM)
        if callable(signal.getsignal(signum))  # a Python handler, not the default
    }
    try:
        # inside the try: a signal between two of these must not leave one replaced
        for signum in held:
            signal.signal(signum, lambda signum, frame: caught.append(signum))
        yield
    finally:
        for signum, previous in held.items():
            signal.signal(signum, previous)
    if caught:  # the first one, as it would have come
        held[caught[0]](caught[0], None)
