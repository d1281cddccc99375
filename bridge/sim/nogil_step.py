"""SUMO's step with Python's GIL released: libsumo's C++ entry point, called through ctypes.

libsumo's SWIG wrapper holds the GIL for the whole of ``simulationStep``
(measured: a thread counting in a loop got 3 % of its free rate while the main
thread stepped), so nothing else in the process can run while SUMO computes
its ~15 ms of a 380-vehicle highway step. ctypes releases the GIL around a
foreign call, so calling ``libsumo::Simulation::step(double)``, which
``_libsumo.so`` exports, does the same work and lets other threads run: the
run scores and writes the previous step meanwhile (``bridge.sim.run``). Measured
on a 30 s highway run: the same frames bit for bit (a hash over every step's
positions and speeds), and the counting thread got 3.6x as many increments
(docs/performance.md; ``tests/bridge/sim/test_nogil_step.py`` checks both).

The price: a C++ exception thrown inside the step (SUMO's error, e.g. a
malformed vehicle in a route file loaded mid-run) cannot cross ctypes into
Python; it would end in ``std::terminate`` and an abort. So while a step runs,
a terminate handler is in place that reads the exception's message, runs the
session's ``on_fatal`` callback (the run marks itself failed in
``runs.parquet`` and closes its files; what is on disk stays readable), prints
one line on the real stderr and exits with code 2, as any other SUMO error
would. Outside a step the previous handler (libstdc++'s) stays in charge.

``SumoSession(release_gil=False)`` (``RunSpec.release_gil``), a libsumo without
the symbol or a platform other than Linux/glibc selects the SWIG call instead.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import Callable

STEP_SYMBOL = "_ZN7libsumo10Simulation4stepEd"  # void libsumo::Simulation::step(double)
EXIT_SUMO_FAILED = 2  # the command line's code for errors that are not a crash


def _libstdcxx():
    # The soname first (libsumo has loaded it already): find_library runs ldconfig in a
    # subprocess, ~2 ms of every run's start.
    try:
        return ctypes.CDLL("libstdc++.so.6")
    except OSError:
        name = ctypes.util.find_library("stdc++")
        if name is None:
            raise
        return ctypes.CDLL(name)


class NogilStep:
    """Calls SUMO's step without the GIL; a SUMO error in it fails the run cleanly.

    ``on_fatal(message)`` runs on the stepping thread, with the GIL, inside the
    failed step: it must not call libsumo. The process exits after it returns.
    """

    _instance: NogilStep | None = None  # the terminate handler needs a way back

    def __init__(self, step_fn, cxx) -> None:
        self._step = step_fn
        self._in_step = False
        self.on_fatal: Callable[[str], None] | None = None
        self.stderr_fd: int | None = None  # where the last line goes (the real stderr)
        # (getattr: a double-underscore name written here would be class-mangled)
        self._current_type = getattr(cxx, "__cxa_current_exception_type")  # noqa: B009
        self._current_type.restype = ctypes.c_void_p
        # std::exception_ptr is returned through a hidden pointer (it is not trivially copyable)
        self._current = cxx._ZSt17current_exceptionv
        self._current.argtypes = (ctypes.c_void_p,)
        self._set_terminate = cxx._ZSt13set_terminatePFvvE
        self._set_terminate.argtypes = (ctypes.c_void_p,)
        self._set_terminate.restype = ctypes.c_void_p
        self._previous = None

    @classmethod
    def bind(cls) -> NogilStep | None:
        """The GIL-free step of the loaded libsumo, or None where it is not available."""
        if not sys.platform.startswith("linux"):
            return None
        try:
            import libsumo

            lib = ctypes.CDLL(libsumo._libsumo.__file__)  # the loaded copy: same simulation
            step_fn = getattr(lib, STEP_SYMBOL)
            cxx = _libstdcxx()
            step = cls(step_fn, cxx)
        except (OSError, AttributeError, ImportError):
            return None
        step_fn.argtypes = (ctypes.c_double,)
        step_fn.restype = None
        return step

    def __call__(self) -> None:
        """One SUMO step (``simulationStep()``), the GIL released for its duration."""
        NogilStep._instance = self
        self._previous = self._set_terminate(_ON_TERMINATE_PTR)
        self._in_step = True
        try:
            self._step(0.0)
        finally:
            self._in_step = False
            self._set_terminate(self._previous)

    def _message(self) -> str:
        """what() of the exception being handled (SUMO's all derive from std::exception)."""
        if not self._current_type():
            return "std::terminate called without an exception"
        box = ctypes.c_void_p()
        self._current(ctypes.byref(box))
        if not box.value:
            return "unknown C++ exception"
        # Itanium C++ ABI: slot 2 of std::exception's vtable is what()
        vtable = ctypes.c_void_p.from_address(box.value).value
        what = ctypes.CFUNCTYPE(ctypes.c_char_p, ctypes.c_void_p)(
            ctypes.c_void_p.from_address(vtable + 2 * ctypes.sizeof(ctypes.c_void_p)).value
        )
        text = what(box.value) or b""
        return " ".join(text.decode("utf-8", "replace").split()) or "unknown SUMO error"

    def _terminate(self) -> None:
        message = f"SUMO step failed: {self._message()}"
        if self.on_fatal is not None:
            try:
                self.on_fatal(message)
            except BaseException as exc:  # the exit below must happen regardless
                message += f" (and closing the run failed: {type(exc).__name__}: {exc})"
        line = f"risknet: error: {message}\n".encode()
        for fd in {2, self.stderr_fd} - {None}:
            try:
                os.write(fd, line)
            except OSError:
                pass
        os._exit(EXIT_SUMO_FAILED)


@ctypes.CFUNCTYPE(None)
def _on_terminate() -> None:
    step = NogilStep._instance
    if step is not None and step._in_step:
        step._terminate()
    if step is not None and step._previous:  # not ours: the handler we replaced
        ctypes.CFUNCTYPE(None)(step._previous)()
    os.abort()


_ON_TERMINATE_PTR = ctypes.cast(_on_terminate, ctypes.c_void_p)

__all__ = ["EXIT_SUMO_FAILED", "STEP_SYMBOL", "NogilStep"]
