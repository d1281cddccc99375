"""Stopping a command or a run by signal: SIGTERM taken as Ctrl-C, and a run's wrap-up
that a second interrupt must not cut short. Light to import (the command line's start
imports it)."""

from __future__ import annotations

import contextlib
import signal
import threading
import time


def raise_interrupt(signum, frame) -> None:
    """A signal handler: the signal stops the main thread as Ctrl-C does."""
    raise KeyboardInterrupt


class DebouncedInterrupt:
    """A signal handler that stops the main thread as Ctrl-C does, once for a burst: a
    signal within ``burst_s`` of the last one that interrupted is dropped.

    For a campaign's worker, whose run must not have its wrap-up cut short by signals
    that repeat the first. Linux sends the parent-death signal each time a child is
    handed to a new parent, and a killed campaign's threads die one after the other, so
    an orphaned worker gets SIGINT two or more times within milliseconds; one that
    landed after the first KeyboardInterrupt and before the wrap-up held signals left
    the run's row 'running' for good (1 killed campaign in 10 under load). A signal
    after the burst interrupts again, in case the first was lost (a KeyboardInterrupt
    raised inside a finaliser is only printed)."""

    BURST_S = 1.0

    def __init__(self, burst_s: float = BURST_S, clock=time.monotonic) -> None:
        self.burst_s, self.clock = burst_s, clock
        self.last: float | None = None

    def __call__(self, signum, frame) -> None:
        now = self.clock()
        if self.last is not None and now - self.last < self.burst_s:
            return
        self.last = now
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
