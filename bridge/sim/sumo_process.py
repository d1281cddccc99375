"""SUMO in a process of its own: the run reads the steps ahead of it from a pipe.

In one process SUMO's step and the run's Python (reading SUMO's results,
scoring, the sinks) take turns: SUMO's step runs without the GIL, but reading
its results is Python too, and at the small scenes, where SUMO's step takes a
fraction of a millisecond, the two threads of ``bridge.sim.finisher`` only
contend for the GIL. With :class:`SumoProcess` a child process owns libsumo,
steps it and builds each ``StepState``, and sends it through a pipe; the run's
process scores and writes. Each then has a core, and the run's steps are the
same ones, in the same order, bit for bit (``tests/bridge/sim/test_sumo_process.py``).

The child runs at most ``LOOKAHEAD`` steps ahead of what the run has taken,
so memory stays bounded and a free-running controller's commands (forwarded
with :meth:`SumoProcess.send_commands`) reach SUMO within that many steps.

What stays in the run's process cannot act on SUMO: a hook that needs
``session.sumo`` (events, a lock-step controller, real-time pacing) runs the
run in one process instead (``bridge.sim.run``). Errors travel back in the pipe
as they would be raised in one process: SUMO refusing to start or failing a
step (SumoError, with SUMO's words), a command SUMO cannot apply (ControlError).
A child that dies without a word (killed) is a SumoError too; a run process that
dies takes the child with it (the pipe breaks at its next send, and Linux's
parent-death signal covers a child blocked elsewhere).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time as wallclock
from collections import Counter
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path

from bridge.sim.session import StepState, SumoError

#: steps the child may compute ahead of the run: two keep both processes busy
#: (one step in the pipe while the next is computed), one more absorbs jitter
LOOKAHEAD = 3
#: [s] how long close waits for the child to close SUMO before it is killed
CLOSE_TIMEOUT_S = 30.0


class SumoProcess:
    """A :class:`bridge.sim.session.SumoSession` in a child process, with the parts of
    its interface a run uses when no hook acts on SUMO. ``close()`` is safe to call
    twice."""

    remote = True  # hooks that would act on SUMO check this (bridge.control.hooks)

    def __init__(
        self,
        command: list[str],
        *,
        log_path: str | Path | None = None,
        release_gil: bool = True,
        duration: float,
    ) -> None:
        self.command = list(command)
        self.log_path = None if log_path is None else str(log_path)
        self.release_gil = release_gil
        self.duration = duration
        self._proc = None
        self._open = False
        self._dt = float("nan")
        self.last_time = 0.0
        self.teleports = 0
        self.sumo_time_s = 0.0  # [s] in the child: SUMO's steps
        self.state_time_s = 0.0  # [s] in the child: reading their results
        self.last_sumo_cpu_s = 0.0
        self.departed_by_kind: Counter[int] = Counter()
        self.wait_s = 0.0  # [s] this process spent waiting for the child's next step
        self.child_peak_rss_mb: float | None = None  # reported by the child at its close
        self.on_fatal: list[Callable[[str], None]] = []  # the child reports it instead
        self.controlled: set[str] = set()
        self._send_lock = threading.Lock()  # commands may come from a Zenoh thread

    # -- lifecycle -------------------------------------------------------
    def start(self) -> None:
        """Start the child and SUMO in it; SumoError with SUMO's words if it refuses."""
        self.launch()
        self.wait_started()

    def launch(self) -> None:
        """Start the child, which starts SUMO; :meth:`wait_started` waits for it (the
        caller may do something else meanwhile)."""
        # A fresh interpreter (not fork: that would copy this process's Zenoh
        # threads; not multiprocessing's spawn: that imports the caller's main
        # module again, which a script without a __main__ guard does not survive).
        states_r, states_w = os.pipe()
        control_r, control_w = os.pipe()
        package_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (package_root, env.get("PYTHONPATH", "")) if p
        )
        try:
            command = [sys.executable, "-m", "bridge.sim.sumo_process"]
            command += [str(states_w), str(control_r), str(os.getpid())]
            self._proc = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                pass_fds=(states_w, control_r),
                env=env,
            )
        finally:
            os.close(states_w)
            os.close(control_r)
        self._states = Connection(states_r, writable=False)
        self._control = Connection(control_w, readable=False)
        self._open = True
        self._send(("start", self.command, self.log_path, self.release_gil,
                    self.duration, LOOKAHEAD))  # fmt: skip

    def wait_started(self) -> None:
        """Wait until SUMO has started in the child; SumoError if it refused."""
        try:
            message = self._receive()
        except BaseException:
            self.close()
            raise
        _, self._dt, self.last_time = message

    @property
    def releases_gil(self) -> bool:
        # SUMO's step does not run in this process: nothing here to overlap it with
        return False

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def close(self) -> None:
        if self._proc is None:
            return
        proc, self._proc = self._proc, None
        self._open = False
        self._send(("close",))
        # Read until the child's last message (its figures) or its end: a child
        # blocked on sending a step it computed ahead gets it taken here.
        deadline = wallclock.monotonic() + CLOSE_TIMEOUT_S
        with contextlib.suppress(EOFError, OSError):
            while (left := deadline - wallclock.monotonic()) > 0 and self._states.poll(left):
                message = self._states.recv()
                if message[0] == "closed":
                    self.child_peak_rss_mb = message[1]
                    break
        try:
            proc.wait(timeout=max(deadline - wallclock.monotonic(), 1.0))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        self._states.close()
        self._control.close()

    def _send(self, message) -> None:
        with self._send_lock, contextlib.suppress(OSError, ValueError):
            self._control.send(message)

    def __enter__(self) -> SumoProcess:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def sumo(self):
        raise SumoError("SUMO runs in its own process here: hooks cannot act on it")

    @property
    def step_length(self) -> float:
        return self._dt

    @property
    def time(self) -> float:
        return self.last_time

    # -- stepping --------------------------------------------------------
    def step(self) -> StepState:
        """The next step's state, computed by the child."""
        if not self._open:
            raise SumoError("the SUMO session is not running")
        t0 = wallclock.perf_counter()
        message = self._receive()
        self.wait_s += wallclock.perf_counter() - t0
        self._send(("credit",))  # the child may compute one more step
        _, state, stats = message
        (self.last_time, self.teleports, self.sumo_time_s, self.state_time_s,
         self.last_sumo_cpu_s, departed) = stats  # fmt: skip
        self.departed_by_kind = Counter(departed)
        return state

    def send_commands(self, commands: list) -> None:
        """External commands (``bridge.control.commands.Command``) for SUMO's next step."""
        if commands and self._open:
            self._send(("commands", commands))

    def _receive(self):
        try:
            message = self._states.recv()
        except (EOFError, OSError):
            self._open = False
            code = None
            if self._proc is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    code = self._proc.wait(timeout=5.0)
            raise SumoError(f"SUMO's process ended without a word (exit code {code})") from None
        if message[0] == "error":
            self._open = False
            _, kind, text = message
            if kind == "ControlError":
                from bridge.control.commands import ControlError

                raise ControlError(text)
            raise SumoError(text if kind == "SumoError" else f"{kind}: {text}")
        return message


def _peak_rss_mb() -> float | None:
    try:
        with open("/proc/self/status", encoding="utf-8") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _die_with_parent(parent: int) -> None:
    """Linux: SIGKILL this process when the run's process dies, even while SUMO steps."""
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            pr_set_pdeathsig = 1
            ctypes.CDLL(None).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent:  # it died before the signal was asked for
        os._exit(1)


def _child(states: Connection, control: Connection) -> None:
    """Start SUMO, then step while the run has given credits, sending every state."""
    from bridge.sim.session import SumoSession

    _, command, log_path, release_gil, duration, credits = control.recv()
    session = SumoSession(command, log_path=log_path, release_gil=release_gil)

    def fatal(message: str) -> None:  # SUMO failed inside a GIL-free step; exit follows
        with contextlib.suppress(OSError):
            states.send(("error", "SumoError", message))

    session.on_fatal.append(fatal)
    try:
        session.start()
    except SumoError as exc:
        states.send(("error", "SumoError", str(exc)))
        return
    if session._nogil is not None:
        session._nogil.stderr_fd = None  # the run reports it; the line goes to the log
    driver = None
    try:
        states.send(("started", session.step_length, session.time))
        dt = session.step_length
        while session.time + 0.5 * dt < duration:
            # the run's messages: credits, commands for the next step, or its close
            while credits == 0 or control.poll():
                message = control.recv()
                if message[0] == "credit":
                    credits += 1
                elif message[0] == "close":
                    return
                else:
                    if driver is None:
                        from bridge.control.driver import ExternalDriver

                        driver = ExternalDriver()
                    driver.apply(session, message[1])
            state = session.step()
            credits -= 1
            stats = (session.last_time, session.teleports, session.sumo_time_s,
                     session.state_time_s, session.last_sumo_cpu_s,
                     dict(session.departed_by_kind))  # fmt: skip
            states.send(("state", state, stats))
        while control.recv()[0] != "close":  # the run takes the last step, then closes
            pass
    except (BrokenPipeError, EOFError):  # the run's process is gone
        return
    except Exception as exc:
        with contextlib.suppress(OSError):
            states.send(("error", type(exc).__name__, str(exc)))
    finally:
        session.close()
        with contextlib.suppress(OSError):
            states.send(("closed", _peak_rss_mb()))


def main(argv: list[str]) -> None:
    states_fd, control_fd, parent = (int(a) for a in argv)
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the run's to handle
    _child(Connection(states_fd, readable=False), Connection(control_fd, writable=False))


if __name__ == "__main__":
    main(sys.argv[1:])


__all__ = ["LOOKAHEAD", "SumoProcess"]
