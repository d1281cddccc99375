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
