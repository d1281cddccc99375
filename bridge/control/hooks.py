"""The run's between-steps hooks for external control and real-time pacing.

- :class:`ControlHook`: lock-step (``--controller KEYEXPR``: after each step is
  scored, one Zenoh query carrying the step's agents and pairs; the reply's commands
  are applied before SUMO's next step, so a run with the same seed and the same
  controller gives the same tables) and free-running (``risknet/<run>/control``:
  whatever arrived since the last step is applied at the next one; what it cannot
  follow is dropped and counted, the run goes on).
- :class:`RealtimePacer`: ``--realtime FACTOR`` holds simulated time to the wall
  clock, and reports the achieved factor and the lag.

The contracts are in docs/control.md and docs/zenoh.md.
"""

from __future__ import annotations

import collections
import sys
import time as wallclock
from collections.abc import Callable

from bridge.control.commands import ControlError, parse_commands
from bridge.control.driver import ExternalDriver
from bridge.control.options import (
    DEFAULT_CONTROLLER_TIMEOUT_S,
    FREE_RUNNING_DEPTH,
    check_controller_key,
)
from bridge.live.codec import agents_arrow, encode_ipc, pairs_arrow
from bridge.live.options import ARROW_STREAM, key
from bridge.store.tables import pairs_schema
from risknet.measures import COLUMNS


class ControlHook:
    """External commands for one run: lock-step with ``controller``, free-running always."""

    def __init__(
        self,
        session,
        run_id: str,
        controller: str | None = None,
        timeout_s: float = DEFAULT_CONTROLLER_TIMEOUT_S,
        report: Callable[[dict], None] | None = None,
    ) -> None:
        import zenoh

        if controller is not None:
            check_controller_key(controller)  # the library's callers too, not only --controller
        self.z, self.run_id = session, run_id
        self.controller, self.timeout_s = controller, timeout_s
        # lock-step needs each step's scores before the next step; free-running, none
        self.lockstep = self.needs_scores = controller is not None
        self.driver = ExternalDriver()
        self.queries = 0
        self.query_s = 0.0  # [s] wall time waiting for the controller
        self.report = report  # receives {"control": self.figures()} when they change
        # free-running: anyone may publish and a vehicle may leave between a put and
        # the next step, so what the run cannot follow is dropped rather than fatal
        self.dropped_messages = 0  # unreadable as a whole (format, limits)
        self.dropped_commands = 0  # readable, but not for this simulation now
        self.last_dropped = ""
        self._reported: dict | None = None
        self._latest = None
        self._schema = pairs_schema(list(COLUMNS))
        self._arrow = zenoh.Encoding(ARROW_STREAM)
        self._inbox: collections.deque = collections.deque(maxlen=FREE_RUNNING_DEPTH)
        self._subscriber = session.declare_subscriber(key(run_id, "control"), self._on_sample)

    def _on_sample(self, sample) -> None:  # a Zenoh thread: keep the bytes, decode later
        self._inbox.append((sample.payload.to_bytes(), str(sample.encoding)))

    def after_step(self, state, scores) -> None:
        if self.lockstep:
            self._latest = scores

    def before_step(self, session, step: int) -> None:
        # every step of every publishing run passes here: without commands, no work
        if not self._inbox and self._latest is None:
            return
        while self._inbox:
            payload, encoding = self._inbox.popleft()
            try:
                commands = parse_commands(payload, encoding)
            except ControlError as exc:
                self.dropped_messages += 1
                self.last_dropped = f"step {step}: {exc}"
                continue
            self.driver.apply(session, commands, refused=lambda c, exc: self._drop(step, exc))
        if self._latest is not None:
            scores, self._latest = self._latest, None
            self.driver.apply(session, self.ask(scores))
        if self.report is not None:
            figures = self.figures()
            if figures != self._reported:
                self._reported = figures
                self.report({"control": figures})

    def _drop(self, step: int, error: ControlError) -> None:
        self.dropped_commands += 1
        self.last_dropped = f"step {step}: {error}"

    def figures(self) -> dict:
        """Commands applied, free-running messages and commands dropped, the last reason."""
        return {
            "applied": self.driver.applied,
            "dropped_messages": self.dropped_messages,
            "dropped_commands": self.dropped_commands,
            "last_dropped": self.last_dropped,
        }

    def ask(self, scores) -> list:
        """One lock-step query with the step's agents (payload) and pairs (attachment)."""
        frame = scores.frame
        meta = {"risknet.run_id": self.run_id, "risknet.step": str(frame.step)}
        meta["risknet.time"] = repr(frame.time)
        agents = encode_ipc(agents_arrow(scores), {**meta, "risknet.table": "agents"})
        pairs = encode_ipc(pairs_arrow(scores, self._schema), {**meta, "risknet.table": "pairs"})
        t0 = wallclock.perf_counter()
        # The first query waits for the controller to come up (a get that no queryable
        # matches returns at once, empty); later ones wait for its reply only.
        deadline = t0 + self.timeout_s
        while True:
            budget = max(deadline - wallclock.perf_counter(), 0.01)
            started = wallclock.perf_counter()
            replies = list(
                self.z.get(
                    self.controller,
                    payload=agents,
                    attachment=pairs,
                    encoding=self._arrow,
                    timeout=budget,
                )
            )
            # A queryable that matched but did not answer in time gives Zenoh's own
            # "Timeout" error reply when the time is up; none that matched (never
            # declared, or gone, even mid-query) gives nothing, at once.
            elapsed = wallclock.perf_counter() - started
            timed_out = bool(replies) and replies[0].ok is None and elapsed >= 0.99 * budget
            if timed_out:
                replies = []
            if replies or self.queries or wallclock.perf_counter() >= deadline:
                break
            wallclock.sleep(0.05)
        first = not self.queries
        self.queries += 1
        self.query_s += wallclock.perf_counter() - t0
        if not replies:
            where = f"step {frame.step}, t = {frame.time:g} s"
            if timed_out:
                why = f"no reply within {self.timeout_s:g} s"
            elif first:
                why = (
                    f"no queryable matched it in {self.timeout_s:g} s (start the controller first)"
                )
            else:  # it answered before: its queryable went away, mid-query or between
                why = "no queryable matches it any more (the controller has gone)"
            raise ControlError(f"controller {self.controller}: {why} ({where})")
        reply = replies[0]
        if reply.ok is None:
            text = reply.err.payload.to_string()[:300]
            raise ControlError(f"controller {self.controller} answered with an error: {text}")
        return parse_commands(reply.ok.payload.to_bytes(), str(reply.ok.encoding))

    def close(self, status: str) -> None:
        try:
            self._subscriber.undeclare()
        except Exception:  # the session may be closed already
            pass


#: [s] the interpreter's thread switch interval while a run is paced
REALTIME_SWITCH_INTERVAL_S = 0.0005
#: [s] the last part of each wait spent spinning rather than sleeping
SPIN_S = 0.002
#: [s] simulated time at the start during which a late step moves the schedule
WARMUP_SIM_S = 1.0


class RealtimePacer:
    """Waits before each step until the wall clock catches up with ``factor`` x sim time.

    ``report`` (if given) receives the figures before every step, for the status
    messages: ``{"realtime": {"factor", "achieved", "lag_s", "max_lag_s"}}``;
    the lag is how far the run is behind its schedule (0 while it keeps up). During
    the first ``WARMUP_SIM_S`` simulated seconds a late step moves the schedule
    instead of counting as lag.
    """

    lockstep = False
    needs_scores = False

    def __init__(self, factor: float, report: Callable[[dict], None] | None = None) -> None:
        if not factor > 0:
            raise ValueError(f"--realtime factor must be > 0, got {factor}")
        self.factor, self.report = factor, report
        self.max_lag_s = 0.0
        self.lag_s = 0.0
        self._t0: float | None = None
        # The stepping thread wakes with the GIL often held by the step finisher (the
        # previous step's scoring and sinks), which hands it over only every switch
        # interval (5 ms by default): measured lags came in multiples of 4 ms. A
        # paced run is mostly idle, so a shorter interval costs little.
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)

    def before_step(self, session, step: int) -> None:
        now = wallclock.perf_counter()
        if self._t0 is None:
            self._t0 = now
        sim_time = session.time
        target = self._t0 + sim_time / self.factor
        if target > now:
            # sleep wakes up to a few ms late on a busy machine: sleep to just before
            # the target, then wait out the rest (at most SPIN_S of one core)
            if target - now > SPIN_S:
                wallclock.sleep(target - now - SPIN_S)
            while (now := wallclock.perf_counter()) < target:
                pass
        if sim_time < WARMUP_SIM_S and now > target:
            # start-up (the first steps load the compiled kernels, ~0.5 s): the
            # schedule starts again from here rather than the run racing to catch up
            self._t0 += now - target
            target = now
        self.lag_s = max(0.0, now - target)
        self.max_lag_s = max(self.max_lag_s, self.lag_s)
        if self.report is not None:  # every step (a dict update): the final status is exact
            self.report({"realtime": self.figures(sim_time, now)})

    def figures(self, sim_time: float, now: float | None = None) -> dict:
        elapsed = (now or wallclock.perf_counter()) - (self._t0 or 0.0)
        return {
            "factor": self.factor,
            "achieved": round(sim_time / elapsed, 4) if elapsed > 0 else None,
            "lag_s": round(self.lag_s, 4),
            "max_lag_s": round(self.max_lag_s, 4),
        }

    def after_step(self, state, scores) -> None:
        return None

    def close(self, status: str) -> None:
        sys.setswitchinterval(self._switch_interval)
