"""The compiled kernels: built ahead of time into a cached extension module, or by numba
just in time.

A module of kernels declares them with a :class:`KernelSet`::

    KERNELS = KernelSet(__name__)

    @KERNELS.kernel("void(float64[:], float32[:])", fastmath=...)
    def scale_kernel(x, out): ...

    KERNELS.bind(globals())

Every kernel is written once, as numba-compatible Python. A kernel with a signature
is *exported*: on first use the set is compiled ahead of time with ``numba.pycc``
into one extension module in the cache directory (in a child process, once per
source version and platform; later processes only import it). Kernels without a
signature (helpers inlined into others, and the few whose arguments vary too much
to declare) are compiled by ``numba.njit`` on first use, as before.

Why: a run that loads numba's JIT pays for it in start-up and memory, and neither
is small next to SUMO (measured in docs/performance.md, "Kernels compiled ahead of
time"): ``import numba`` about 0.2 s and 53 MiB, and the first call of the cached
kernels another 0.3 s and 60 MiB (LLVM, and scipy's BLAS that numba loads). The
compiled module imports in milliseconds and needs neither numba nor LLVM; the
kernels' code and their speed are the same (``tests/risknet/test_compiled.py``
checks both paths against each other).

``RISKNET_KERNELS=jit`` selects numba's JIT for every kernel (what happens anyway
where the module cannot be built, e.g. without a C compiler: one line on stderr
says why, once per source version). The modules live in ``kernels/`` of the
project's cache (:func:`cache_root`: ``RISKNET_CACHE``, else ``~/.cache/risknet``,
where the scenario networks are cached too).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import platform
import subprocess
import sys
import tempfile
import threading
import types
from dataclasses import dataclass, field
from pathlib import Path

MODE_ENV = "RISKNET_KERNELS"
CACHE_ENV = "RISKNET_CACHE"
# numba.njit's options for every kernel unless it says otherwise: cached on disk,
# and the GIL released while it runs (SUMO steps on the other thread meanwhile)
DEFAULT_OPTIONS = {"cache": True, "nogil": True}
BUILD_TIMEOUT_S = 900.0  # a slow machine compiles a set in about a minute
# Versions of one module's kernels kept in the cache, the most recently built: two
# checkouts of different versions sharing the cache (a branch beside main, a clean
# clone testing beside a working tree) then do not rebuild each other's kernels, a
# minute each time, nor find them deleted in the middle of a run or a test suite.
KEPT_VERSIONS = 4


@dataclass
class _Kernel:
    name: str
    func: types.FunctionType
    signature: str | None
    options: dict = field(default_factory=dict)


def cache_root() -> Path:
    """The project's cache folder: compiled kernels here, scenario networks in
    ``sumo_scenarios`` (``RISKNET_CACHE``, else ``~/.cache/risknet``)."""
    given = os.environ.get(CACHE_ENV)
    if given:
        return Path(given).expanduser()
    return Path.home() / ".cache" / "risknet"


class _Stub:
    """What a module's kernel name holds until first called: resolves the set, then
    forwards. Callers that looked the name up before (``from m import kernel``) keep
    the stub, which forwards without resolving again."""

    def __init__(self, kernels: KernelSet, name: str) -> None:
        self._kernels, self._name = kernels, name
        self._target = None
        self.__name__ = name
        self.__doc__ = kernels.kernels[name].func.__doc__

    def __call__(self, *args):
        target = self._target
        if target is None:
            target = self._target = self._kernels.resolve(self._name)
        return target(*args)

    def __repr__(self) -> str:
        return f"<kernel {self._kernels.module}.{self._name}>"


class KernelSet:
    """The kernels of one module: declared with :meth:`kernel`, made callable by
    :meth:`bind` at the end of the module, compiled on first call."""

    def __init__(self, module: str) -> None:
        self.module = module
        self.kernels: dict[str, _Kernel] = {}
        self._namespace: dict | None = None
        self._lock = threading.Lock()
        self._compiled = None  # the ahead-of-time module, once loaded
        self._tried = False
        self._jit: dict | None = None
        self.mode: str | None = None  # "aot" or "jit", once resolved

    def kernel(self, signature: str | None = None, **options):
        """Declare a kernel (numba.njit ``options`` on top of :data:`DEFAULT_OPTIONS`);
        ``signature`` (numba's notation, arrays of any layout) exports it ahead of
        time."""

        def declare(func):
            opts = {**DEFAULT_OPTIONS, **options}
            self.kernels[func.__name__] = _Kernel(func.__name__, func, signature, opts)
            return func

        return declare

    def bind(self, namespace: dict) -> None:
        """Replace each kernel in the module's ``namespace`` by a stub that compiles on
        first call (nothing is compiled or imported at module import)."""
        self._namespace = namespace
        for name in self.kernels:
            namespace[name] = _Stub(self, name)

    # -- resolution ------------------------------------------------------------------

    def resolve(self, name: str):
        """The compiled ``name``: ahead of time where the set has been built (built now
        if not yet), numba's JIT otherwise; the module's name is rebound to it."""
        with self._lock:
            if not self._tried:
                self._tried = True
                if os.environ.get(MODE_ENV, "aot").lower() != "jit":
                    self._compiled = self._load_or_build()
                self.mode = "aot" if self._compiled is not None else "jit"
            kernel = self.kernels[name]
            if self._compiled is not None and kernel.signature is not None:
                target = getattr(self._compiled, name)
            else:
                target = self.jit_world()[name]
            self._namespace[name] = target
            return target

    def jit_world(self) -> dict:
        """Every kernel compiled by ``numba.njit``, calling each other: a copy of the
        module's globals in which each kernel name is its numba dispatcher (the
        module's own names may hold stubs or ahead-of-time functions meanwhile)."""
        if self._jit is None:
            from numba import njit

            world = dict(self._namespace)
            for kernel in self.kernels.values():
                f = kernel.func
                clone = types.FunctionType(f.__code__, world, f.__name__, f.__defaults__,
                                           f.__closure__)  # fmt: skip
                clone.__qualname__, clone.__module__ = f.__qualname__, f.__module__
                clone.__doc__ = f.__doc__
                world[kernel.name] = njit(**kernel.options)(clone)
            self._jit = world
        return self._jit

    # -- the ahead-of-time module -------------------------------------------------------

    def source_key(self) -> str:
        """What the compiled module depends on: the kernels' source file, this file (the
        build recipe), Python, numpy's version, the platform and the CPU it is built
        for (:func:`host_cpu`)."""
        digest = hashlib.sha256()
        for path in (sys.modules[self.module].__file__, __file__):
            digest.update(Path(path).read_bytes())
        import numpy

        for part in (sys.version, numpy.__version__, platform.machine(), platform.system(),
                     host_cpu()):  # fmt: skip
            digest.update(part.encode())
        return digest.hexdigest()[:16]

    def module_name(self) -> str:
        return f"rk_{self.module.replace('.', '_')}_{self.source_key()}"

    def _paths(self) -> tuple[Path, Path, Path]:
        name = self.module_name()
        folder = cache_root() / "kernels"
        suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
        return folder / f"{name}{suffix}", folder / f"{name}.failed", folder / f"{name}.lock"

    def _import(self, path: Path):
        spec = importlib.util.spec_from_file_location(path.name.split(".")[0], path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    def _load_or_build(self):
        try:
            so, failed, lock = self._paths()
            if so.exists():
                return self._import(so)
            if failed.exists():  # this version could not be built here: JIT, quietly
                return None
            so.parent.mkdir(parents=True, exist_ok=True)
            import fcntl

            with open(lock, "w") as held:
                fcntl.flock(held, fcntl.LOCK_EX)  # another process may be building it
                if not so.exists() and not failed.exists():
                    self._build(so, failed)
            return self._import(so) if so.exists() else None
        except Exception as exc:  # an unwritable cache, a broken module: numba's JIT
            print(f"risknet: kernels of {self.module} compiled just in time ({exc})",
                  file=sys.stderr)  # fmt: skip
            return None

    def _build(self, so: Path, failed: Path) -> None:
        print(f"risknet: compiling the kernels of {self.module} ahead of time, once "
              "(about a minute)", file=sys.stderr, flush=True)  # fmt: skip
        with tempfile.TemporaryDirectory(dir=so.parent) as tmp:
            command = [sys.executable, "-m", "risknet.compiled", self.module, self.module_name(),
                       tmp]  # fmt: skip
            env = {**os.environ, MODE_ENV: "jit"}
            try:
                done = subprocess.run(command, capture_output=True, text=True, env=env,
                                      timeout=BUILD_TIMEOUT_S)  # fmt: skip
                reason = (done.stderr.strip().splitlines() or [f"exit {done.returncode}"])[-1]
            except subprocess.TimeoutExpired:
                done, reason = None, f"no module after {BUILD_TIMEOUT_S:.0f} s"
            built = Path(tmp) / so.name
            if done is not None and done.returncode == 0 and built.exists():
                os.replace(built, so)
                _prune_versions(so.parent, f"rk_{self.module.replace('.', '_')}")
                return
        failed.write_text(reason + "\n", encoding="utf-8")
        print(f"risknet: the kernels of {self.module} could not be compiled ahead of time "
              f"({reason}); numba compiles them just in time instead", file=sys.stderr)  # fmt: skip


def host_cpu() -> str:
    """The CPU model and its instruction-set flags, from ``/proc/cpuinfo`` (cheap: a run
    must not load LLVM to ask), or "" where that cannot be read.

    Where it is known, the module is compiled for this CPU, as numba's JIT compiles
    for it: AVX2, AVX-512 and FMA where the CPU has them. On the 2-core EPYC the
    engine's kernels took 7-12 % less time than compiled for the generic x86-64 CPU
    (docs/performance.md). The key of the cached module includes it, so a cache
    shared by machines with other CPUs (a home folder on a cluster) keeps one module
    per CPU and never loads code a CPU cannot run. Where it is unknown, the module is
    built for the architecture's generic CPU."""
    global _HOST_CPU
    if _HOST_CPU is None:
        _HOST_CPU = read_cpu("/proc/cpuinfo")
    return _HOST_CPU


def read_cpu(cpuinfo: str | Path) -> str:
    """``model|flags`` of the first processor in a ``/proc/cpuinfo`` listing (the flags
    sorted; ARM's ``Features`` count as flags); "" without flags or without the file."""
    model = flags = ""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = " ".join(sorted(value.split()))
                if model and flags:
                    break
    except OSError:
        pass
    return f"{model}|{flags}" if flags else ""


_HOST_CPU: str | None = None


def _prune_versions(folder: Path, prefix: str, keep: int = KEPT_VERSIONS) -> None:
    """Delete all but the ``keep`` most recently built versions of one module's kernels
    in ``folder``: the files ``PREFIX_<16 hex digits>.*`` (the extension module, its
    lock, a failure marker), grouped by version and ordered by their newest file."""
    versions: dict[str, list[Path]] = {}
    for path in folder.glob(f"{prefix}_*"):
        name = path.name.split(".")[0]
        key = name[len(prefix) + 1 :]
        if len(key) == 16 and all(c in "0123456789abcdef" for c in key):
            versions.setdefault(name, []).append(path)

    def built(name: str) -> float:
        times = []
        for path in versions[name]:
            try:
                times.append(path.stat().st_mtime)
            except OSError:  # removed meanwhile by another process
                pass
        return max(times, default=0.0)

    for name in sorted(versions, key=built, reverse=True)[keep:]:
        for path in versions[name]:
            path.unlink(missing_ok=True)


def _compile_ahead(module: str, name: str, out_dir: str) -> None:
    """The child process of a build: every exported kernel of ``module``'s set into the
    extension module ``name`` in ``out_dir``, each with its njit options (fastmath, the
    GIL released) and its helpers compiled in."""
    import importlib

    from numba.core.cpu_options import FastMathOptions
    from numba.pycc import CC
    from numba.pycc import compiler as pycc_compiler

    kernels: KernelSet = importlib.import_module(module).KERNELS
    world = kernels.jit_world()
    by_func = {}
    cc = CC(name)
    cc.output_dir = out_dir
    if host_cpu():  # the CPU named in the module's key (see host_cpu)
        from numba.core import codegen

        cc.target_cpu = "host"
        # with the CPU's own feature flags, as the JIT takes them: a model name alone
        # implies features that a virtual machine may have turned off
        codegen.AOTCPUCodegen._customize_tm_features = codegen.CPUCodegen._get_host_cpu_features
    for kernel in kernels.kernels.values():
        if kernel.signature is not None:
            func = world[kernel.name].py_func
            by_func[func] = kernel.options
            cc.export(kernel.name, kernel.signature)(func)
    # numba.pycc compiles every export with one set of default flags; apply each
    # kernel's own (fastmath, nogil) as its njit would
    compile_extra = pycc_compiler.compile_extra

    def with_options(typingctx, targetctx, func, args, return_type, flags, locals, **kw):
        options = by_func.get(func, {})
        flags = flags.copy()
        flags.release_gil = bool(options.get("nogil", False))
        if options.get("fastmath"):
            flags.fastmath = FastMathOptions(options["fastmath"])
        return compile_extra(typingctx, targetctx, func, args, return_type, flags, locals, **kw)

    pycc_compiler.compile_extra = with_options
    cc.compile()


if __name__ == "__main__":
    _compile_ahead(*sys.argv[1:4])
