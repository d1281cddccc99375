"""Where the start of a run goes: imports, scenario build, SUMO start, first scored step.

Prints seconds per stage in one fresh process (run it a few times: the first
run after a change to a kernel file builds its compiled module, risknet/compiled.py). Usage:
``python tools/startup_parts.py [FAMILY]`` (default intersection).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time


def _since_process_start() -> float:
    """Seconds since this process was created (/proc: clock ticks since boot)."""
    with open("/proc/self/stat", encoding="ascii") as f:
        started = int(f.read().rsplit(")", 1)[1].split()[19])
    with open("/proc/uptime", encoding="ascii") as f:
        uptime = float(f.read().split()[0])
    return uptime - started / os.sysconf("SC_CLK_TCK")


def main() -> None:
    family = sys.argv[1] if len(sys.argv) > 1 else "intersection"
    parts = {"interpreter": _since_process_start()}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        now = time.perf_counter()
        parts[name] = now - t0
        t0 = now

    import bridge.cli  # noqa: F401  (what `risknet` imports before parsing)

    lap("import bridge.cli")
    import bridge.sim.run  # noqa: F401  (what `risknet run` imports)

    lap("import bridge.sim.run")
    import sumo_scenarios
    from bridge.sim.session import SumoSession, build_sumo_command

    built = sumo_scenarios.build(family, {}, 1, 1.0, tempfile.mkdtemp())
    lap("scenario build (cached net)")
    command = build_sumo_command(
        net_file=built.net_file, route_files=built.route_files,
        additional_files=built.additional_files, scenario_options=built.sumo_options,
        step_length=0.1, seed=1, duration=1.0,
    )  # fmt: skip
    session = SumoSession(command)
    session.start()
    lap("SUMO start (libsumo import included)")
    state = session.step()
    lap("first SUMO step")
    from risknet.config import EngineConfig
    from risknet.engine import score_frame

    score_frame(state.frame, EngineConfig())
    lap("first score (compiled kernels imported)")
    score_frame(state.frame, EngineConfig())
    lap("second score")
    session.close()
    for name, seconds in parts.items():
        print(f"{name:<46}{seconds:7.3f} s")
    print(f"{'to the first scored step':<46}{sum(parts.values()) - parts['second score']:7.3f} s")


if __name__ == "__main__":
    main()
