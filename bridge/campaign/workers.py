"""Where a campaign's runs execute: one run in a worker process, a local pool of spawned
workers that replaces the ones that die, or Ray tasks."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from bridge.campaign.lock import hold_shared
from bridge.campaign.spec import CampaignError
from bridge.live.options import LiveOptions
from bridge.sim.interrupts import DebouncedInterrupt
from bridge.sim.run import execute_run
from bridge.sim.spec import RunSpec
from bridge.store.layout import clear_run


# -- running one task (in a worker process, local or Ray) ----------------------------------
@dataclass(frozen=True)
class RunTask:
    """What a worker process needs for one run (picklable)."""

    spec: RunSpec
    zenoh: LiveOptions | None = None
    env: tuple[tuple[str, str], ...] = ()


def run_task(task: RunTask, report: Callable[[float], None] | None = None) -> dict:
    """Run one campaign run in this process; never raises (the error is in the result)."""
    from bridge.sim.allocator import retain_freed_heap
    from bridge.store.runs import remove_run, this_worker

    for key, value in task.env:
        os.environ[key] = value
    retain_freed_heap()  # as the risknet command does (bridge/sim/allocator.py)
    spec = task.spec
    started = time.perf_counter()
    result: dict[str, Any] = {"run_id": spec.run_id, "worker": this_worker()}
    bus = None
    try:
        # the row first: a redo (--force) that dies before writing its own must not
        # leave the old 'completed' row over data cleared here
        remove_run(spec.out, spec.run_id)
        clear_run(spec.out, spec.scenario, spec.run_id)
        sinks: tuple = ()
        if task.zenoh is not None:
            from bridge.live.bus import open_bus
            from bridge.live.sink import zenoh_sink_factory
            from bridge.sim.network import network_sink_factory

            bus = open_bus(task.zenoh)
            sinks = (network_sink_factory(bus), zenoh_sink_factory(bus, task.zenoh))
        on_step = None
        if report is not None:

            def on_step(sim_time: float, agents: int, pairs: int) -> None:
                report(sim_time)

        summary = execute_run(spec, on_step=on_step, sinks=sinks)
        result.update(status=summary.status, error=None)
    except KeyboardInterrupt:
        result.update(status="interrupted", error="interrupted")
    except BaseException as exc:  # a failed run must not take the campaign down
        text = " ".join(str(exc).split())
        result.update(status="failed", error=f"{type(exc).__name__}: {text}"[:2000])
    finally:
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.close()
    result["wall_s"] = time.perf_counter() - started
    return result


#: prctl(2) option: the signal this process gets when its parent dies
_PR_SET_PDEATHSIG = 1


def _interrupt_when_orphaned(parent_pid: int) -> None:
    """Ask Linux to send SIGINT to this worker when the campaign's process dies (even by
    SIGKILL): the run in flight then ends as an interrupted run, as on Ctrl-C, instead
    of going on with nobody to settle it. Elsewhere nothing is asked."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGINT), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # it died before the request was in place
        os.kill(os.getpid(), signal.SIGINT)


def _take_interrupts() -> None:
    """How a worker takes SIGINT and SIGTERM (in its main thread)."""
    # SIGTERM (a scheduler or systemd signalling the whole process group) stops the run
    # as the campaign's own interrupt does: it records itself, nothing is lost.
    # SIGINT is how the campaign stops a run (its time is up, Ctrl-C) and how an orphan
    # learns that the campaign died. A campaign started in the background of a script
    # (`risknet campaign ... &`, nohup) has SIGINT ignored, and its spawned workers
    # inherited that: killed, the campaign left them running their runs to the end.
    # One interrupt for a burst of them: an orphan gets the parent-death signal more
    # than once, and the repeats would cut its run's wrap-up short.
    interrupt = DebouncedInterrupt()
    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)


def _worker_main(conn, lock_path=None, parent_pid=None) -> None:
    """Run the tasks the parent sends, one SUMO session at a time, until told to stop.

    After a run that did not complete the process exits, so the next run gets
    a fresh process (libsumo's state after an error is not trusted). The worker
    holds the campaign's lock, shared, for its life (``bridge.campaign.lock``),
    and is interrupted when the campaign's process dies.
    """
    _take_interrupts()
    try:
        if parent_pid is not None:
            _interrupt_when_orphaned(parent_pid)
        # kept in this frame for the process's life: the lock lasts as long as its file
        lock = hold_shared(lock_path) if lock_path is not None else True
    except KeyboardInterrupt:
        return
    if lock is None:  # another campaign holds the data now: run nothing
        return
    last = [0.0]
    current: list[str] = [""]

    def report(sim_time: float) -> None:
        now = time.monotonic()
        if now - last[0] >= 0.25:
            last[0] = now
            with contextlib.suppress(OSError):
                conn.send(("step", current[0], sim_time))

    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            return
        if task is None:
            return
        current[0] = task.spec.run_id
        result = run_task(task, report)
        try:
            conn.send(("done", task.spec.run_id, result))
        except OSError:
            return
        if result["status"] != "completed":
            sys.exit(1)


def check_ray_address(address: str) -> None:
    """Refuse a Ray address (``HOST:PORT`` or ``ray://HOST:PORT``) where nothing listens:
    ray.init retries such an address for minutes before it gives up."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or address == "auto":
        return  # "auto" and other forms: Ray's own lookup
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as exc:
        raise CampaignError(
            f"--address {address}: no Ray cluster reachable there ({exc.strerror or exc})"
        ) from None


def _death_reason(pid: int | None, exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"worker process {pid} died: killed by {name} (exit code {exitcode})"
    return f"worker process {pid} exited with code {exitcode} before reporting a result"


# -- engines ------------------------------------------------------------------------------
class EngineCallbacks:
    """Callbacks the engines call: started(task, worker), step(run_id, sim_time),
    finished(task, result)."""

    def __init__(self, started, step, finished) -> None:
        self.started, self.step, self.finished = started, step, finished


#: [s] a run told to stop (its time is up, or Ctrl-C) gets this long to record its own
#: end before its process is killed: a run stops within a step, then writes what it holds
STOP_GRACE_S = 10.0


def timed_out_message(limit: float, killed_after: float | None = None) -> str:
    """Why a run stopped for its time failed: interrupted, or killed ``killed_after``
    seconds after an interrupt it did not heed."""
    how = (
        "interrupted"
        if killed_after is None
        else f"killed, as it did not stop within {killed_after:g} s of being interrupted"
    )
    return f"timed out: still running after {limit:g} s of wall time (run_timeout); {how}"


def timed_out_result(task: RunTask, limit: float, killed_after: float | None, **more) -> dict:
    """The result of a run stopped for its time (either engine): failed, whatever it
    recorded itself; ``died``, so its row is rewritten over the 'interrupted' it wrote."""
    error = timed_out_message(limit, killed_after)
    return {"run_id": task.spec.run_id, "status": "failed", "error": error, "died": True, **more}


@dataclass
class _Worker:
    proc: Any
    conn: Any
    task: RunTask | None = None
    result: dict | None = None
    deadline: float | None = None  # time.monotonic() when its run's time is up
    kill_at: float | None = None  # set once interrupted for its time: when to kill it
    killed: bool = False  # killed for its time, after the grace


class _LocalPool:
    """A pool of ``workers`` spawned processes; each runs one run at a time and is
    reused for the next, and a process that dies is replaced by a fresh one. A run
    still going after ``run_timeout`` seconds is interrupted, then killed if it does
    not stop within ``grace`` seconds, and recorded failed."""

    def __init__(
        self,
        tasks: Sequence[RunTask],
        workers: int,
        cb: EngineCallbacks,
        lock_path=None,
        run_timeout: float | None = None,
        grace: float | None = None,
    ) -> None:
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")
        self.lock_path = lock_path
        self.run_timeout = run_timeout
        self.grace = STOP_GRACE_S if grace is None else grace
        self.pending = deque(tasks)
        self.workers, self.cb = workers, cb
        self.pool: dict[int, _Worker] = {}  # sentinel -> worker

    def spawn(self) -> _Worker:
        parent_end, child_end = self.ctx.Pipe(duplex=True)
        proc = self.ctx.Process(
            target=_worker_main,
            args=(child_end, self.lock_path, os.getpid()),
            name="risknet-campaign-worker",
        )
        proc.start()
        child_end.close()
        worker = self.pool[proc.sentinel] = _Worker(proc, parent_end)
        return worker

    def assign(self, worker: _Worker) -> None:
        worker.kill_at = None
        if self.pending:
            worker.task, worker.result = self.pending.popleft(), None
            if self.run_timeout is not None:
                worker.deadline = time.monotonic() + self.run_timeout
            worker.conn.send(worker.task)
            self.cb.started(worker.task, worker.proc.pid)
        else:
            worker.task = None
            with contextlib.suppress(OSError):
                worker.conn.send(None)

    def drain(self, worker: _Worker) -> None:
        """Take up what the worker sent: progress, and a finished run's result."""
        try:
            while worker.conn.poll():
                kind, run_id, value = worker.conn.recv()
                if worker.task is None or run_id != worker.task.spec.run_id:
                    continue
                if kind == "step":
                    self.cb.step(run_id, value)
                else:
                    task, worker.task = worker.task, None
                    if worker.kill_at is not None and value["status"] != "completed":
                        wall_s = value.get("wall_s")
                        value = self._timed_out(task, worker, wall_s=wall_s)
                    self.cb.finished(task, value)
                    if value["status"] == "completed" and worker.kill_at is None:
                        self.assign(worker)
                    elif value["status"] == "completed":
                        # it finished as it was interrupted for its time: the interrupt
                        # may still be on its way, and would end the next run it took
                        worker.task = None
                        with contextlib.suppress(OSError):
                            worker.conn.send(None)
        except (EOFError, OSError):
            pass

    def _timed_out(self, task: RunTask, worker: _Worker, wall_s=None) -> dict:
        killed_after = self.grace if worker.killed else None
        return timed_out_result(task, self.run_timeout, killed_after,
                                worker_pid=worker.proc.pid, wall_s=wall_s)  # fmt: skip

    def enforce_deadlines(self) -> None:
        """Interrupt each run whose time is up; kill those that ignored it for ``grace``."""
        now = time.monotonic()
        for worker in self.pool.values():
            if worker.task is None or worker.deadline is None or now < worker.deadline:
                continue
            if worker.kill_at is None:
                worker.kill_at = now + self.grace
                with contextlib.suppress(ProcessLookupError):
                    os.kill(worker.proc.pid, signal.SIGINT)
            elif now >= worker.kill_at and not worker.killed:
                worker.killed = True
                worker.proc.kill()  # reaped by the loop, which records why

    def _lost(self, worker: _Worker, status: str, error: str) -> None:
        """The worker's run ended without a result of its own (it died or was stopped)."""
        self.cb.finished(
            worker.task,
            {
                "run_id": worker.task.spec.run_id,
                "status": status,
                "error": error,
                "died": True,
                "worker_pid": worker.proc.pid,
            },
        )

    def _reap(self, sentinel: int) -> None:
        worker = self.pool.pop(sentinel)
        self.drain(worker)
        worker.proc.join()
        worker.conn.close()
        if worker.task is not None and worker.kill_at is not None:  # killed for its time
            task, worker.task = worker.task, None
            self.cb.finished(task, self._timed_out(task, worker))
        elif worker.task is not None:  # it died during a run
            self._lost(worker, "failed", _death_reason(worker.proc.pid, worker.proc.exitcode))
        if self.pending and len(self.pool) < self.workers:
            self.assign(self.spawn())

    def run(self) -> None:
        from multiprocessing.connection import wait

        for _ in range(min(self.workers, len(self.pending))):
            self.spawn()
        for worker in list(self.pool.values()):
            self.assign(worker)
        while self.pool:
            by_conn = {w.conn: w for w in self.pool.values()}
            ready = wait([*self.pool, *by_conn], timeout=0.5)
            for obj in ready:
                if obj in by_conn:
                    self.drain(by_conn[obj])
            for obj in ready:
                if obj in self.pool:
                    self._reap(obj)
            self.enforce_deadlines()

    def stop(self) -> None:
        """Ctrl-C or an error of our own: stop the runs in flight, record them as interrupted."""
        self.pending.clear()
        for worker in self.pool.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(worker.proc.pid, signal.SIGINT)
        deadline = time.monotonic() + STOP_GRACE_S
        for worker in self.pool.values():
            worker.proc.join(max(0.0, deadline - time.monotonic()))
            if worker.proc.is_alive():
                worker.proc.kill()
                worker.proc.join()
            self.drain(worker)
            if worker.task is not None:
                self._lost(worker, "interrupted", "campaign interrupted")


def run_local(
    tasks: Sequence[RunTask],
    workers: int,
    cb: EngineCallbacks,
    lock_path=None,
    run_timeout: float | None = None,
    grace: float | None = None,
) -> None:
    """Run ``tasks`` on a pool of ``workers`` spawned local processes (:class:`_LocalPool`);
    each holds the campaign's lock at ``lock_path`` (``bridge.campaign.lock``) shared.
    A run still going after ``run_timeout`` wall seconds is stopped and recorded failed."""
    pool = _LocalPool(tasks, workers, cb, lock_path, run_timeout, grace)
    try:
        pool.run()
    except BaseException:
        pool.stop()
        raise


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def run_ray(
    tasks: Sequence[RunTask],
    workers: int | None,
    address: str | None,
    cb: EngineCallbacks,
    run_timeout: float | None = None,
):
    import logging

    try:
        import ray
    except ImportError:
        raise CampaignError(
            "--engine ray needs Ray: pip install 'risknet[ray]' (or pip install ray)"
        ) from None
    from ray.exceptions import RayError

    started_here = not ray.is_initialized()
    if started_here:
        options: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
        if address:
            check_ray_address(address)
            ray.init(address=address, **options)
        else:
            os.environ.setdefault("RAY_AUTH_MODE", "disabled")
            ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False, **options)
    try:
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(run_task)
        pending = deque(tasks)
        active: dict[Any, RunTask] = {}
        deadline: dict[Any, float] = {}  # a run's time counts from when Ray is handed it
        stopping: dict[Any, list] = {}  # cancelled for its time: [when to force, forced]
        try:
            while pending or active:
                while pending and len(active) < workers:
                    task = pending.popleft()
                    ref = remote.remote(task)
                    active[ref] = task
                    if run_timeout is not None:
                        deadline[ref] = time.monotonic() + run_timeout
                    cb.started(task, None)
                ready, _ = ray.wait(list(active), num_returns=1, timeout=0.5)
                for ref in ready:
                    task = active.pop(ref)
                    try:
                        result = ray.get(ref)
                    except RayError as exc:
                        first = next((ln for ln in str(exc).splitlines() if ln.strip()), "")
                        result = {
                            "run_id": task.spec.run_id,
                            "status": "failed",
                            "error": f"{type(exc).__name__}: {first.strip()}"[:2000],
                            "died": True,
                        }
                    if ref in stopping and result.get("status") != "completed":
                        killed_after = STOP_GRACE_S if stopping[ref][1] else None
                        result = timed_out_result(task, run_timeout, killed_after)
                    cb.finished(task, result)
                now = time.monotonic()
                for ref in active:
                    if ref in stopping:
                        if not stopping[ref][1] and now >= stopping[ref][0]:
                            ray.cancel(ref, force=True)  # it ignored the interrupt
                            stopping[ref][1] = True
                    elif ref in deadline and now >= deadline[ref]:
                        ray.cancel(ref)  # a KeyboardInterrupt in the task: it records its end
                        stopping[ref] = [now + STOP_GRACE_S, False]
        except BaseException:
            for ref, task in active.items():
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
                cb.finished(
                    task,
                    {
                        "run_id": task.spec.run_id,
                        "status": "interrupted",
                        "error": "campaign interrupted",
                        "died": True,
                    },
                )
            raise
    finally:
        if started_here:
            ray.shutdown()


# -- the campaign run ---------------------------------------------------------------------
