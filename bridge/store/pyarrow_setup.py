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

``bridge.store`` calls it on import, before any of its modules converts
anything. Where pandas is loaded already, or pyarrow lacks the internals used
here, it does nothing: pyarrow then loads pandas as it always did.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys

_hook: _ResyncOnImport | None = None


class _RefuseImport(importlib.abc.MetaPathFinder):
    """``import pandas`` raises ImportError while this finder is first in line."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("pandas is deferred while pyarrow initialises")
        return None


class _ResyncingLoader(importlib.abc.Loader):
    """pandas' own loader; once the module has run, pyarrow checks for pandas again."""

    def __init__(self, loader) -> None:
        self._loader = loader

    def __getattr__(self, name):  # resources, code and the rest: pandas' loader's
        return getattr(self._loader, name)

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        self._loader.exec_module(module)
        try:
            _tell_pyarrow()
        except Exception:  # pyarrow then finds pandas at its next own check, as before
            pass


class _ResyncOnImport(importlib.abc.MetaPathFinder):
    """Finds pandas the usual way and wraps its loader; removes itself after one use."""

    def find_spec(self, name, path=None, target=None):
        if name != "pandas":
            return None
        _remove_hook()
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _ResyncingLoader(spec.loader)
        return spec


def _tell_pyarrow() -> None:
    import pyarrow.lib

    pyarrow.lib._pandas_api.pd  # noqa: B018  (pyarrow's check: imports its pandas shim now)


def _remove_hook() -> None:
    global _hook
    if _hook is not None and _hook in sys.meta_path:
        sys.meta_path.remove(_hook)
    _hook = None


def defer_pandas() -> bool:
    """Initialise pyarrow without pandas (see the module docstring); True when it did."""
    global _hook
    if "pandas" in sys.modules or _hook is not None:
        return False
    import pyarrow.lib

    shim = getattr(pyarrow.lib, "_pandas_api", None)
    if shim is None or not hasattr(type(shim), "have_pandas"):  # the class: no check yet
        return False
    refuse = _RefuseImport()
    sys.meta_path.insert(0, refuse)
    try:
        seen = shim.have_pandas  # pyarrow asks once and remembers the answer
        import pyarrow.dataset  # noqa: F401  (its first import asks for pandas too)
    finally:
        sys.meta_path.remove(refuse)
    if seen:  # pandas got in before us after all
        return False
    _hook = _ResyncOnImport()
    sys.meta_path.insert(0, _hook)
    return True


__all__ = ["defer_pandas"]
