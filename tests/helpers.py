"""Shared helpers for tests that run the real `risknet` command."""

import os
import signal
import subprocess
import sys
import time

import pyarrow.dataset as ds


def risknet(*args, env=None, timeout=300, check=True):
    """Run `python -m bridge.cli ARGS` in a fresh process (libsumo: one simulation per process)."""
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"risknet {args} exited {proc.returncode}:\n{proc.stderr}")
    return proc


def read_table(root, table):
    return ds.dataset(root / table, format="parquet", partitioning="hive").to_table()


# SUMO fails inside a step at t = 3 s (after 30 steps of 0.1 s): it cannot write the
# state file asked for. A user error that only shows while stepping.
SUMO_FAILS_AT_3S = "--save-state.times 3 --save-state.files /nonexistent-dir/state.xml"


def sorted_table(root, table, keys):
    """A table of one run as pandas, without its run id, categories as strings, sorted
    by ``keys``: what two runs of the same inputs must agree on exactly."""
    frame = read_table(root, table).drop_columns(["run"]).to_pandas()
    for col in frame.columns:
        if frame[col].dtype.name == "category":
            frame[col] = frame[col].astype(str)
    return frame.sort_values(keys).reset_index(drop=True)


def kill_run_when(args, ready, what: str, timeout: float = 120.0, how: int = signal.SIGKILL) -> int:
    """Start `python -m bridge.cli ARGS`, wait until ``ready()`` holds (polled), then
    send it ``how`` (SIGKILL: a real crash at a chosen moment); its exit code. Fails if
    the command exits first or ``ready`` never holds within ``timeout`` seconds (``what``
    names it)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", *map(str, args)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            if proc.poll() is not None:
                raise AssertionError(f"risknet {args} exited first:\n{proc.stderr.read().decode()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout:g} s")
            time.sleep(0.1)
        os.kill(proc.pid, how)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    if how == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
    return proc.returncode


def tgkill(pid: int, tid: int, signum: int) -> None:
    """Send ``signum`` to one thread of process ``pid``: the kernel may hand a process's
    signal to any of its threads, while Python runs the handler in the main thread."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    syscall_tgkill = 234  # x86_64 (the tests that use it skip elsewhere)
    assert libc.syscall(syscall_tgkill, pid, tid, signum) == 0, ctypes.get_errno()


def a_thread_besides_main(pid: int) -> int:
    """The newest thread of process ``pid`` other than its main thread."""
    others = [int(t) for t in os.listdir(f"/proc/{pid}/task") if int(t) != pid]
    assert others, f"process {pid} has no thread besides its main one"
    return max(others)


def run_python(code: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``code`` run by a fresh Python (a run of its own, signals its own); it exits 0."""
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done


def sigterm_to_a_thread(argv, ready: str) -> int:
    """Start ``argv``; once its first line of output has ``ready`` in it, send SIGTERM to
    one of its threads other than main (one of Zenoh's); its exit code (killed after 30 s)."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert ready in proc.stdout.readline(), proc.stderr.read()
        tgkill(proc.pid, a_thread_besides_main(proc.pid), signal.SIGTERM)
        return proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


#: tgkill by its syscall number, /proc/PID/task: Linux on x86_64 only
TGKILL_HERE = sys.platform.startswith("linux") and os.uname().machine == "x86_64"
