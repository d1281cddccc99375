"""A run's process never loads pandas (nor numba: its kernels are compiled ahead of
time), and pyarrow still sees pandas once someone loads it."""

import subprocess
import sys

import pytest


def _python(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


@pytest.mark.sumo
def test_a_whole_run_loads_neither_pandas_nor_numba(tmp_path):
    out = _python(f"""
import sys
from bridge.sim.run import execute_run
from bridge.sim.spec import RunSpec
s = execute_run(RunSpec("intersection", duration=3.0, out={str(tmp_path / "d")!r},
                        events=("failed_yield:at=1",)))
print(s.status, s.steps, "pandas" in sys.modules, "numba" in sys.modules,
      "pyarrow.dataset" in sys.modules)
""")
    # nor pyarrow.dataset, whose libraries and filesystems hold 14 MiB
    assert out.splitlines()[-1] == "completed 30 False False False"
    # and the data reads back (here, in a process that has pandas)
    import pyarrow.dataset as ds

    pairs = ds.dataset(tmp_path / "d" / "pairs", partitioning="hive").to_table()
    encounters = ds.dataset(tmp_path / "d" / "encounters", partitioning="hive").to_table()
    assert pairs.num_rows > 0 and encounters.num_rows > 0


def test_importing_bridge_store_loads_no_pyarrow_until_it_is_used():
    out = _python("""
import sys
import bridge.cli, bridge.store.layout, bridge.sim.session
print("pyarrow" in sys.modules)
import pyarrow as pa, numpy as np
pa.array(np.array(["a"], dtype=object))  # a conversion that would load pandas
print("pandas" in sys.modules)
""")
    assert out.split() == ["False", "False"]


def test_pyarrow_sees_pandas_imported_afterwards():
    out = _python("""
import sys
import numpy as np
import bridge.store, pyarrow as pa
from bridge.store.pyarrow_setup import defer_pandas
assert "pandas" not in sys.modules
assert pa.array(np.array([1.0, np.nan])).null_count == 0  # converted without pandas
import pyarrow.dataset  # its first import asks for pandas: refused, as above
assert "pandas" not in sys.modules
import pandas as pd
# a Series is a pandas object again: NaN becomes null, as pyarrow does with pandas
print(pa.array(pd.Series([1.0, np.nan])).null_count,
      pa.Table.from_pandas(pd.DataFrame({"a": [1, 2]})).num_rows,
      pa.table({"b": [3]}).to_pandas().shape, defer_pandas())
""")
    assert out == "1 2 (1, 1) False"


def test_nothing_changes_where_pandas_came_first():
    out = _python("""
import pandas as pd, numpy as np
import bridge.store, pyarrow as pa
from bridge.store import pyarrow_setup
print(pyarrow_setup._waiting, pa.array(pd.Series([np.nan])).null_count)
""")
    assert out == "[] 1"
