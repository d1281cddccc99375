"""Let pyarrow convert arrays without loading pandas; let it see pandas once it is loaded.

pyarrow imports pandas the first time it converts anything (``pa.array`` asks
whether its input is a pandas object, even for a numpy array) and the first time
``pyarrow.dataset`` is imported (``pq.read_table`` does), whenever pandas is
installed. A run never hands pyarrow a pandas object, yet loading pandas cost it
about 0.3 s of start-up and 40 MiB of memory (docs/performance.md, "A run
without pandas").

:func:`defer_pandas` answers pyarrow's first question with "no pandas", while
``import pandas`` fails for a moment, and imports ``pyarrow.dataset`` in that
moment too. From then on pyarrow treats numpy and Python inputs as it would
without pandas installed. The moment pandas is imported afterwards, by anyone,
a hook tells pyarrow so (its own check, re-run), and everything pandas-aware
in pyarrow (``pa.array`` of a Series, ``to_pandas``) works as usual.

``pyarrow.dataset`` is not imported here: it maps its own libraries and
pyarrow's filesystems (14 MiB of resident memory), and a run never needs it
(it writes with ``ParquetWriter`` and reads ``runs.parquet`` as one file).
Wherever it is imported later, ``import pandas`` fails for the moment of that
import too.

``bridge.store`` calls it on import, before any of its modules converts
anything; where pyarrow is not loaded yet, the work waits for its import (so a
process that never uses pyarrow, e.g. bare SUMO stepping, does not load it).
Where pandas is loaded already, or pyarrow lacks the internals used here, it
does nothing: pyarrow then loads pandas as it always did.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
from collections.abc import Callable

_waiting: list[_OnImport] = []  # the hooks not yet used
_deferred = False  # defer_pandas has done its work (or set it waiting)


class _RefuseImport(importlib.abc.MetaPathFinder):
    """``import pandas`` raises ImportError while this finder is first in line."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("pandas is deferred while pyarrow initialises")
        return None


class _ThenLoader(importlib.abc.Loader):
    """A package's own loader; once its module has run, ``then()``."""

    def __init__(self, loader, then: Callable[[], None]) -> None:
        self._loader, self._then = loader, then

    def __getattr__(self, name):  # resources, code and the rest: the package loader's
        return getattr(self._loader, name)

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        self._loader.exec_module(module)
        try:
            self._then()
        except Exception:  # never fail the import itself: pyarrow then works as it would
            pass


class _OnImport(importlib.abc.MetaPathFinder):
    """Finds the module ``name`` the usual way, replaces its loader by
    ``wrap(loader)`` and removes itself (one use)."""

    def __init__(self, name: str, wrap: Callable) -> None:
        self.name, self.wrap = name, wrap

    def find_spec(self, name, path=None, target=None):
        if name != self.name:
            return None
        _unhook(self)
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = self.wrap(spec.loader)
        return spec


class _RefusingLoader(_ThenLoader):
    """A module's own loader that refuses ``import pandas`` while the module runs
    (unless pandas is loaded by then)."""

    def __init__(self, loader) -> None:
        super().__init__(loader, lambda: None)

    def exec_module(self, module) -> None:
        if "pandas" in sys.modules:
            self._loader.exec_module(module)
            return
        refuse = _RefuseImport()
        sys.meta_path.insert(0, refuse)
        try:
            self._loader.exec_module(module)
        finally:
            sys.meta_path.remove(refuse)


def _hook(name: str, then: Callable[[], None] | None = None) -> None:
    """Once ``name`` is imported, ``then()``; without ``then``, import it with pandas
    refused."""
    wrap = _RefusingLoader if then is None else lambda loader: _ThenLoader(loader, then)
    hook = _OnImport(name, wrap)
    _waiting.append(hook)
    sys.meta_path.insert(0, hook)


def _unhook(hook: _OnImport) -> None:
    if hook in sys.meta_path:
        sys.meta_path.remove(hook)
    if hook in _waiting:
        _waiting.remove(hook)


def _tell_pyarrow() -> None:
    import pyarrow.lib

    pyarrow.lib._pandas_api.pd  # noqa: B018  (pyarrow's check: imports its pandas shim now)


def _initialise_pyarrow() -> None:
    """pyarrow's first pandas check with pandas refused, and the same for the first
    import of ``pyarrow.dataset`` whenever it comes."""
    if "pandas" in sys.modules:
        return
    import pyarrow.lib

    shim = getattr(pyarrow.lib, "_pandas_api", None)
    if shim is None or not hasattr(type(shim), "have_pandas"):  # the class: no check yet
        return
    refuse = _RefuseImport()
    sys.meta_path.insert(0, refuse)
    try:
        seen = shim.have_pandas  # pyarrow asks once and remembers the answer
        # Arrow's C++ asks too, the first time it infers the type of Python objects
        # (it looks for pandas' NA and Timestamp types), and remembers the answer
        import numpy

        pyarrow.lib.array(numpy.array(["a"], dtype=object))
    finally:
        sys.meta_path.remove(refuse)
    if "pyarrow.dataset" not in sys.modules:  # its first import asks for pandas too
        _hook("pyarrow.dataset")
    if not seen:
        _hook("pandas", _tell_pyarrow)


def defer_pandas() -> bool:
    """Initialise pyarrow without pandas now, or once pyarrow is imported (see the
    module docstring); False where pandas is loaded already or it was done before."""
    global _deferred
    if "pandas" in sys.modules or _deferred:
        return False
    _deferred = True
    if "pyarrow" in sys.modules:
        _initialise_pyarrow()
    else:
        _hook("pyarrow", _initialise_pyarrow)
    return True


__all__ = ["defer_pandas"]
