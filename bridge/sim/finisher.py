"""Where a run's steps are finished (scored, written, counted): inline or on a second thread.

``bridge.sim.run.execute_run`` hands every step to a :class:`StepFinisher`. SUMO's
step runs without the GIL (``bridge.sim.nogil_step``), so the finishing work of
step k can run on a second thread while SUMO computes step k+1.
"""

from __future__ import annotations

import collections
import threading
import time as wallclock
from collections.abc import Callable

from bridge.sim.session import StepState
from risknet.frame import PairScores


class StepFinisher:
    """Finishes each step (``finish(state, scores)``) inline, or on a second thread.

    The second thread pays only while SUMO's step, which runs without the GIL, is
    long enough to hide the finishing work: at default demand the intersection
    and the roundabout step in 0.1-0.2 ms of SUMO time, and there the two threads
    only contend for the GIL (measured 0.91-0.93x the inline loop), while the
    default highway (~2 ms) gains 1.2-1.3x and the 380-vehicle one (~15 ms)
    about 1.2x. So each step is finished in the background while the smoothed
    CPU time of SUMO's step is above ``BACKGROUND_ABOVE_S`` and inline once it
    falls below ``INLINE_BELOW_S`` (the gap between them keeps the mode from
    flapping); runs start in the background, so that the first step's kernel
    loading (~0.45 s) overlaps SUMO's next steps. Either way steps are finished
    in order and the results are the same. The figures: docs/performance.md.

    In the background the stepping thread may run ahead by up to ``max_agents``
    queued agents (at least one step): about 50 steps of the 380-vehicle
    highway, two of a 10k-agent scene, so memory stays bounded.

    Once a step fails the finisher stays failed: no later step is finished,
    whether it was queued before the failure or submitted after it (a sink never
    sees a step after the one it failed on). The failure is kept apart from the
    error to report: the first error is raised on the stepping thread at its next
    ``submit`` (and again at every later one) or at ``close``, and ``failed`` is
    set as soon as it is recorded.
    """

    BACKGROUND_ABOVE_S = 1.0e-3
    INLINE_BELOW_S = 0.5e-3

    def __init__(self, finish: Callable, background: bool, max_agents: int = 20_000) -> None:
        self._finish = finish
        self._error: BaseException | None = None  # the first failure; never cleared
        self._error_raised = False  # close raises it only if no submit has
        self.failed = threading.Event()
        self._thread = None
        self._inline = not background
        self._sumo_cpu_s: float | None = None  # smoothed CPU time of SUMO's step
        self.max_agents = max_agents
        self.background_steps = 0
        self.wait_s = 0.0  # [s] the stepping thread spent waiting for the finisher
        if background:
            self._queue: collections.deque = collections.deque()
            self._queued_agents = 0
            self._changed = threading.Condition()
            self._thread = threading.Thread(target=self._loop, name="risknet-finisher", daemon=True)
            self._thread.start()

    def _loop(self) -> None:
        while True:
            with self._changed:
                while not self._queue:
                    self._changed.wait()
                item = self._queue[0]
            if item is None:
                return
            if not self.failed.is_set():
                try:
                    self._finish(*item)
                except BaseException as exc:
                    self._fail(exc)
            with self._changed:
                self._queue.popleft()
                self._queued_agents -= item[0].frame.n
                self._changed.notify_all()

    def _fail(self, exc: BaseException) -> None:
        if self._error is None:
            self._error = exc
            self.failed.set()

    def _raise(self) -> None:
        if self._error is not None:
            self._error_raised = True
            raise self._error

    def _put(self, item, agents: int) -> None:
        t0 = wallclock.perf_counter()
        with self._changed:
            while self._queue and self._queued_agents + agents > self.max_agents:
                self._changed.wait()
            self._queue.append(item)
            self._queued_agents += agents
            self._changed.notify_all()
        self.wait_s += wallclock.perf_counter() - t0

    def _drain(self) -> None:
        t0 = wallclock.perf_counter()
        with self._changed:
            while self._queue:
                self._changed.wait()
        self.wait_s += wallclock.perf_counter() - t0

    def _choose(self, sumo_cpu_s: float) -> None:
        smooth = self._sumo_cpu_s
        smooth = sumo_cpu_s if smooth is None else 0.9 * smooth + 0.1 * sumo_cpu_s
        self._sumo_cpu_s = smooth
        if self._inline and smooth > self.BACKGROUND_ABOVE_S:
            self._inline = False
        elif not self._inline and smooth < self.INLINE_BELOW_S:
            self._drain()  # the queued steps first: order is kept
            self._inline = True

    def submit(self, state: StepState, scores: PairScores | None, sumo_cpu_s: float) -> None:
        """Finish one step; ``sumo_cpu_s``: CPU time of the SUMO step that made it."""
        if self._thread is not None:
            self._choose(sumo_cpu_s)  # may wait for the queued steps: raise after it
        self._raise()
        if self._inline:
            try:
                self._finish(state, scores)
            except BaseException as exc:
                self._fail(exc)
                self._error_raised = True
                raise
            return
        self.background_steps += 1
        self._put((state, scores), state.frame.n)

    def close(self, raise_error: bool = True) -> None:
        """Wait until every submitted step is finished or dropped (idempotent); raise
        the first error unless a ``submit`` already has, or ``raise_error`` is false."""
        if self._thread is not None:
            self._put(None, 0)
            t0 = wallclock.perf_counter()
            self._thread.join()
            self.wait_s += wallclock.perf_counter() - t0
            self._thread = None
        if raise_error and not self._error_raised:
            self._raise()


__all__ = ["StepFinisher"]
