"""The start-up figure is taken with the project's bytecode written, as a warm
installation has it, even where PYTHONDONTWRITEBYTECODE keeps Python from writing it."""

import os
import re
import subprocess
import sys

from bridge.benchmarks.sumo import compile_bytecode


def test_after_compiling_a_run_imports_no_project_module_from_source():
    assert compile_bytecode() is True
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    # -v names each module's code object: "from '/…/x.pyc'" when read from bytecode,
    # "from /…/x.py" (unquoted) when compiled from source
    result = subprocess.run(
        [sys.executable, "-v", "-c", "import bridge.cli, bridge.sim.run, bridge.live.sink"],
        capture_output=True, text=True, env=env, check=True,
    )  # fmt: skip
    loaded = re.findall(r"^# code object from (\S+)$", result.stderr, flags=re.M)
    ours = [path for path in loaded
            if re.search(r"[/\\](bridge|risknet|sumo_scenarios)[/\\]", path)]  # fmt: skip
    assert len(ours) > 30, loaded[:5]  # the run's own modules were imported
    from_source = [path for path in ours if not path.endswith(".pyc'")]
    assert from_source == []
