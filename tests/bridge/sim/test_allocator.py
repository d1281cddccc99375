"""The service keeps freed heap memory (bridge/sim/allocator.py): checked in a fresh
process, since mallopt is process-wide."""

import subprocess
import sys

import pytest

CHECK = """
import numpy as np
from bridge.sim.allocator import retain_freed_heap

def faults():
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt

def churn():
    # like a large step: many 4 MB columns alive at once, then all freed
    before = faults()
    for _ in range(5):
        cols = [np.ones(1_000_000, dtype=np.float32) for _ in range(14)]
        del cols
    return faults() - before

churn()
default = churn()
applied = retain_freed_heap()
churn()
print(applied, default, churn())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_columns_do_not_fault_their_pages_in_again():
    out = subprocess.run(
        [sys.executable, "-c", CHECK], capture_output=True, text=True, check=True
    ).stdout.split()
    applied, default, retained = out[0] == "True", int(out[1]), int(out[2])
    assert applied
    # 5 rounds x 56 MB: the default faults ~70k pages in again, retained almost none
    assert default > 20_000
    assert retained < default / 10


def test_the_environment_wins():
    env_check = "import bridge.sim.allocator as a; print(a.retain_freed_heap())"
    out = subprocess.run(
        [sys.executable, "-c", env_check],
        capture_output=True,
        text=True,
        check=True,
        env={"MALLOC_TRIM_THRESHOLD_": "131072", "PATH": ""},
    ).stdout.strip()
    assert out == "False"


GIVE_BACK = """
import numpy as np
from bridge.sim.allocator import give_back_freed_heap, retain_freed_heap

def anon_mib():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("RssAnon:")) / 1024

assert retain_freed_heap()
keep = []

def churn(mib):  # like a run's row groups: MB-sized buffers among small objects that stay
    blocks = []
    for _ in range(mib):
        blocks.append(np.ones(1 << 17))  # 1 MiB
        keep.append(np.ones(16))

churn(200)
kept = anon_mib()
first = give_back_freed_heap()
after = anon_mib()
churn(150)  # the same pages faulted in again: no growth past the last give-back's level
again = give_back_freed_heap()
steady = anon_mib()
churn(400)  # past it: given back again
grown = anon_mib()
third = give_back_freed_heap()
print(kept, first, after, again, steady, grown, third, anon_mib())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_freed_heap_is_given_back_once_resident_memory_grows():
    out = subprocess.run(
        [sys.executable, "-c", GIVE_BACK], capture_output=True, text=True, check=True
    ).stdout.split()
    kept, after, steady, grown, last = (float(out[k]) for k in (0, 2, 4, 5, 7))
    first, again, third = (out[k] == "True" for k in (1, 3, 6))
    # the 200 MiB freed stay resident while retained, and go back on the first request
    assert first and kept - after > 150, out
    # 150 MiB churned again stay below that level: kept, for the next steps to reuse
    assert not again and steady - after > 100, out
    # 400 MiB take it past the level: given back
    assert third and grown - last > 300, out
