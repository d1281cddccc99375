"""The kernels compiled ahead of time: built once per cache, shared by processes, the same
results as numba's JIT, and numba's JIT wherever they cannot be built."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

# Every exported kernel once: all measures of a random frame (neighbours, field,
# lane, 2-D TTC, RSS, DRF), the encounter tracker over three steps and PET. Prints
# the mode and whether numba was imported; saves every result to argv[1].
PROBE = r"""
import sys
import numpy as np
import pyarrow as pa
from risknet.engine import score_frame
from risknet.frame import Frame
from bridge.store.encounters import EncounterParams, EncounterTracker, post_encroachment_times

rng = np.random.default_rng(7)
n = 300
ids = [f"a{k}" for k in range(n)]
frame = Frame.from_kinematics(
    step=0, time=0.0, agent_id=ids, kind=rng.integers(0, 6, n).astype(np.int8),
    x=rng.uniform(0, 300, n), y=rng.uniform(0, 30, n), heading=rng.uniform(-3.1, 3.1, n),
    speed=rng.uniform(0, 35, n), length=rng.uniform(0.3, 15, n), width=rng.uniform(0.3, 2.6, n),
    lane=rng.choice(["a", "b", ""], n), speed_limit=rng.choice([np.nan, 13.9], n),
    leader_id=rng.choice(ids + [""] * n, n), leader_gap=rng.uniform(-1, 80, n),
)
scores = score_frame(frame)
out = {"i": scores.pairs.i, "j": scores.pairs.j, **scores.measures}
tracker = EncounterTracker(0.1)
codes = np.arange(n, dtype=np.int64)
for step in range(3):
    keep = rng.random(scores.pairs.size) < 0.8
    i, j = scores.pairs.i[keep], scores.pairs.j[keep]
    tracker.update(0.1 * step, codes[i], codes[j], frame.kind[i], frame.kind[j],
                   {name: values[keep] for name, values in scores.measures.items()})
vocabulary = np.array(ids, dtype=object)
found = tracker.result(vocabulary)
agents = pa.table({"time": np.repeat([0.0, 0.1, 0.2], n), "agent_id": ids * 3,
                   "x": np.tile(frame.x, 3), "y": np.tile(frame.y, 3),
                   "width": np.tile(frame.width, 3), "heading": np.tile(frame.heading, 3)})
out["pet"] = post_encroachment_times(agents, vocabulary, found, EncounterParams())
out["min_distance"] = np.asarray(found["min_distance"])
np.savez(sys.argv[1], **out)
import risknet.fast, bridge.store.encounters
print(risknet.fast.KERNELS.mode, bridge.store.encounters.KERNELS.mode, "numba" in sys.modules)
"""


def _probe(tmp_path: Path, name: str, **env) -> subprocess.Popen:
    environment = {**os.environ, **env}
    return subprocess.Popen(
        [sys.executable, "-c", PROBE, str(tmp_path / f"{name}.npz")],
        env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _finish(proc: subprocess.Popen) -> tuple[str, str]:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return out.strip(), err


def _same(a: Path, b: Path) -> None:
    left, right = np.load(a), np.load(b)
    assert sorted(left.files) == sorted(right.files)
    assert left["i"].size > 1000 and np.isfinite(left["pet"]).any()
    for name in left.files:
        np.testing.assert_allclose(left[name], right[name], rtol=2e-6, atol=1e-6,
                                   equal_nan=True, err_msg=name)  # fmt: skip


def test_two_processes_build_once_and_match_the_jit(tmp_path):
    cache = tmp_path / "cache"
    # both start on an empty cache: one builds, the other waits on the lock
    first, second = (_probe(tmp_path, name, RISKNET_CACHE=str(cache)) for name in "ab")
    jit = _probe(tmp_path, "jit", RISKNET_KERNELS="jit", RISKNET_CACHE=str(cache))
    (out_a, err_a), (out_b, err_b), (out_jit, _) = _finish(first), _finish(second), _finish(jit)
    assert out_a == out_b == "aot aot False"  # numba is not even imported
    assert out_jit == "jit jit True"
    builds = (err_a + err_b).count("ahead of time, once")
    assert builds == 2, err_a + err_b  # one per kernel module, by one of the two processes
    modules = sorted(
        p.name.split(".")[0].rsplit("_", 1)[0] for p in (cache / "kernels").glob("rk_*.so")
    )
    assert modules == ["rk_bridge_store_encounters", "rk_risknet_fast"]
    _same(tmp_path / "a.npz", tmp_path / "b.npz")
    _same(tmp_path / "a.npz", tmp_path / "jit.npz")
    # a third process only imports them
    out_c, err_c = _finish(_probe(tmp_path, "c", RISKNET_CACHE=str(cache)))
    assert out_c == "aot aot False" and "ahead of time" not in err_c


def test_a_failed_build_falls_back_to_the_jit_once(tmp_path):
    cache = tmp_path / "cache"
    env = {"RISKNET_CACHE": str(cache), "CC": "/bin/false", "CXX": "/bin/false"}
    out, err = _finish(_probe(tmp_path, "a", **env))
    assert out == "jit jit True"
    lines = [line for line in err.splitlines() if "could not be compiled ahead of time" in line]
    assert len(lines) == 2, err  # one line per kernel module, saying why
    assert len(list((cache / "kernels").glob("*.failed"))) == 2
    # the next process does not try again, and says nothing
    out, err = _finish(_probe(tmp_path, "b", **env))
    assert out == "jit jit True" and "ahead of time" not in err
    _same(tmp_path / "a.npz", tmp_path / "b.npz")


def test_an_unusable_cache_falls_back_to_the_jit(tmp_path):
    blocked = tmp_path / "a-file"
    blocked.write_text("not a folder")
    out, err = _finish(_probe(tmp_path, "a", RISKNET_CACHE=str(blocked)))
    assert out == "jit jit True"
    assert err.count("compiled just in time") == 2, err


def test_the_cache_keeps_the_latest_versions_of_a_module(tmp_path):
    """Building a version prunes the cache to the most recently built few of that
    module (so that checkouts of different versions sharing it do not rebuild each
    other's kernels), and leaves every other module's files alone."""
    from risknet.compiled import _prune_versions

    def version(name: str, built: float, suffixes=(".so", ".lock")) -> list:
        files = [tmp_path / f"{name}{suffix}" for suffix in suffixes]
        for path in files:
            path.write_text("")
            os.utime(path, (built, built))
        return files

    newest = version("rk_risknet_fast_" + "a" * 16, 400.0)
    second = version("rk_risknet_fast_" + "b" * 16, 300.0, (".so",))
    failed = version("rk_risknet_fast_" + "c" * 16, 200.0, (".failed", ".lock"))
    oldest = version("rk_risknet_fast_" + "d" * 16, 100.0)
    other = version("rk_risknet_fast_extra_" + "e" * 16, 50.0)  # another module
    _prune_versions(tmp_path, "rk_risknet_fast", keep=3)
    assert all(p.exists() for p in (*newest, *second, *failed, *other))
    assert not any(p.exists() for p in oldest)
    _prune_versions(tmp_path, "rk_risknet_fast", keep=1)
    assert all(p.exists() for p in (*newest, *other))
    assert not any(p.exists() for p in (*second, *failed))


def test_the_cpu_is_read_from_cpuinfo(tmp_path):
    from risknet.compiled import read_cpu

    x86 = tmp_path / "x86"
    x86.write_text(
        "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"
        "flags\t\t: sse2 avx2 fpu\n\nprocessor\t: 1\nmodel name\t: Other\nflags\t\t: sse2\n"
    )
    assert read_cpu(x86) == "AMD EPYC|avx2 fpu sse2"  # the first processor, flags sorted
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd aes\n")
    assert read_cpu(arm) == "|aes asimd fp"
    no_flags = tmp_path / "none"
    no_flags.write_text("processor\t: 0\nmodel name\t: Something\n")
    assert read_cpu(no_flags) == ""  # unknown: the module is built for the generic CPU
    assert read_cpu(tmp_path / "missing") == ""


def test_the_module_key_names_the_cpu(monkeypatch):
    # a cache shared by machines with other CPUs must never load another CPU's module
    from risknet import compiled, fast

    key = fast.KERNELS.source_key()
    monkeypatch.setattr(compiled, "_HOST_CPU", "Another CPU|avx2 fpu sse2")
    assert fast.KERNELS.source_key() != key
    monkeypatch.setattr(compiled, "_HOST_CPU", "")
    generic = fast.KERNELS.source_key()
    assert generic != key
