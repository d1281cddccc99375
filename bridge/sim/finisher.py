"""Where a run's steps are finished (scored, written, counted): inline or on a second thread.

``bridge.sim.run.execute_run`` hands every step to a :class:`StepFinisher`. SUMO's
step runs without the GIL (``bridge.sim.nogil_step``), so the finishing work of
step k can run on a second thread while SUMO computes step k+1.
"""

from __future__ import annotations

import collections
import threading
import time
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

    With ``finish_many`` (a run whose hooks need no step's scores), steps that wait
    are finished several at a time, ``finish_many(states)``: scored in one engine
    call and written together, which spreads the per-call cost of the numpy glue
    over the steps (docs/performance.md). Inline, a step waits for at most
    ``BATCH_STEPS`` steps or ``BATCH_AGENTS`` agents, and at most ``BATCH_WAIT_S``
    of wall time (live subscribers and paced runs see every step soon). In the
    background the second thread, once it finds a step queued, waits for a batch the
    same way: up to ``BATCH_STEPS`` steps, ``BATCH_AGENTS`` agents or ``BATCH_WAIT_S``
    after the first was queued. Without that wait it kept up with SUMO and took the
    steps one at a time: the default city (~200 road users, SUMO's step ~3 ms)
    finished 1.1 steps a batch (5.4 with the wait) and paid the numpy calls of
    scoring and alerting once per step (docs/performance.md, "Batches in the
    background").

    Once a step fails the finisher stays failed: no later step is finished,
    whether it was queued before the failure or submitted after it (a sink never
    sees a step after the one it failed on). The failure is kept apart from the
    error to report: the first error is raised on the stepping thread at its next
    ``submit`` (and again at every later one) or at ``close``, and ``failed`` is
    set as soon as it is recorded.
    """

    BACKGROUND_ABOVE_S = 1.0e-3
    INLINE_BELOW_S = 0.5e-3
    # Many steps spread the numpy calls around a call to the kernels and the sinks'
    # coding: a small scene has few pairs a step, and there those calls are most of
    # the finishing (the default roundabout, ~11 road users: 17% less finishing time
    # a step with up to 128 steps a batch than with 32). A busier scene meets the
    # agents' bound first (the intersection, ~33: ~62 steps). 2,048 agents keep a
    # batch's transient columns to a few MB: the default city (~170 agents, finished
    # in the background) peaked 6-9 MiB higher batched than one step at a time.
    BATCH_STEPS = 128
    BATCH_AGENTS = 2048
    BATCH_WAIT_S = 0.02

    def __init__(
        self,
        finish: Callable,
        background: bool,
        max_agents: int = 20_000,
        finish_many: Callable | None = None,
    ) -> None:
        self._finish = finish
        self._finish_many = finish_many
        self._held: list[StepState] = []  # inline steps waiting for finish_many
        self._held_agents = 0
        self._held_since = 0.0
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
            self._queued_at: collections.deque = collections.deque()  # time.monotonic()
            self._queued_agents = 0
            self._draining = False
            self._changed = threading.Condition()
            self._thread = threading.Thread(target=self._loop, name="risknet-finisher", daemon=True)
            self._thread.start()

    def _loop(self) -> None:
        while True:
            with self._changed:
                while not self._queue:
                    self._changed.wait()
                self._wait_for_batch()
                items = self._take()
            if not items:  # the end
                return
            if not self.failed.is_set():
                try:
                    if len(items) == 1:
                        self._finish(*items[0])
                    else:
                        self._finish_many([state for state, _ in items])
                except BaseException as exc:
                    self._fail(exc)
            with self._changed:
                for item in items:
                    self._queue.popleft()
                    self._queued_at.popleft()
                    self._queued_agents -= item[0].frame.n
                self._changed.notify_all()

    def _wait_for_batch(self) -> None:
        """(Under the lock, the queue not empty.) Until a batch is queued, or the first
        queued step has waited ``BATCH_WAIT_S``, when steps are finished together.
        Real time, not ``wallclock``: a clock moved by hand must not stall the thread."""
        if self._finish_many is None:
            return
        queue = self._queue
        while not (
            self._batch_full(len(queue), self._queued_agents)
            or queue[-1] is None  # the end: the rest now
            or queue[-1][1] is not None  # a scored step is finished on its own
            or self._draining
        ):
            left = self._queued_at[0] + self.BATCH_WAIT_S - time.monotonic()
            if left <= 0.0:
                return
            self._changed.wait(left)

    def _batch_full(self, steps: int, agents: int) -> bool:
        """Whether ``steps`` steps of ``agents`` agents in all make a batch (inline or in
        the background alike)."""
        return steps >= self.BATCH_STEPS or agents >= self.BATCH_AGENTS

    def _take(self) -> list:
        """The steps at the queue's head to finish together (under the lock)."""
        head = self._queue[0]
        if head is None:
            return []
        if self._finish_many is None:
            return [head]
        items, agents = [], 0
        limit = self.BATCH_STEPS
        for item in self._queue:
            if item is None or len(items) >= limit:
                break
            if item[1] is not None:  # scored already: finished on its own
                if not items:
                    items.append(item)
                break
            agents += item[0].frame.n
            if items and agents > self.BATCH_AGENTS:
                break
            items.append(item)
        return items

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
            self._queued_at.append(time.monotonic())
            self._queued_agents += agents
            self._changed.notify_all()
        self.wait_s += wallclock.perf_counter() - t0

    def _drain(self) -> None:
        t0 = wallclock.perf_counter()
        with self._changed:
            self._draining = True  # the second thread takes what is queued at once
            self._changed.notify_all()
            while self._queue:
                self._changed.wait()
            self._draining = False
        self.wait_s += wallclock.perf_counter() - t0

    def _choose(self, sumo_cpu_s: float) -> None:
        smooth = self._sumo_cpu_s
        smooth = sumo_cpu_s if smooth is None else 0.9 * smooth + 0.1 * sumo_cpu_s
        self._sumo_cpu_s = smooth
        if self._inline and smooth > self.BACKGROUND_ABOVE_S:
            self._finish_held()  # before any later step: order is kept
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
            if self._finish_many is not None and scores is None:
                self._hold(state)
                return
            self._finish_held()  # any held step first: order is kept
            self._inline_call(self._finish, state, scores)
            return
        self.background_steps += 1
        self._put((state, scores), state.frame.n)

    def _inline_call(self, fn: Callable, *args) -> None:
        try:
            fn(*args)
        except BaseException as exc:
            self._fail(exc)
            self._error_raised = True
            raise

    def _hold(self, state: StepState) -> None:
        if not self._held:
            self._held_since = wallclock.perf_counter()
        self._held.append(state)
        self._held_agents += state.frame.n
        if (
            self._batch_full(len(self._held), self._held_agents)
            or wallclock.perf_counter() - self._held_since >= self.BATCH_WAIT_S
        ):
            self._finish_held()

    def _finish_held(self) -> None:
        held, self._held, self._held_agents = self._held, [], 0
        if not held or self.failed.is_set():
            return
        if len(held) == 1:
            self._inline_call(self._finish, held[0], None)
        else:
            self._inline_call(self._finish_many, held)

    def close(self, raise_error: bool = True) -> None:
        """Wait until every submitted step is finished or dropped (idempotent); raise
        the first error unless a ``submit`` already has, or ``raise_error`` is false."""
        held_error = None
        try:
            self._finish_held()  # raised now, so no later submit raises it again
        except BaseException as exc:
            held_error = exc
        if self._thread is not None:
            self._put(None, 0)
            t0 = wallclock.perf_counter()
            self._thread.join()
            self.wait_s += wallclock.perf_counter() - t0
            self._thread = None
        if raise_error and held_error is not None:
            raise held_error
        if raise_error and not self._error_raised:
            self._raise()


__all__ = ["StepFinisher"]
