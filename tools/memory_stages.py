"""Resident memory of a full run at its stages, split into private and file-backed pages.

Stages: after the imports a run makes, after the kernels load, after Zenoh
opens, at the end of the run (and its peak); then the same for bare stepping
of the same scenario in a second process. ``RssFile`` is mapped library code
(numba's LLVM, Arrow, libsumo, ...), which processes on one machine share;
``RssAnon`` is this process's own heap. Usage:
``python tools/memory_stages.py [--duration 30] [--family highway]`` (the
highway gets the bench's ~380-vehicle parameters).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path


def _status(key: str) -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _line(stage: str) -> None:
    rss, anon, file, peak = (_status(k) for k in ("VmRSS:", "RssAnon:", "RssFile:", "VmHWM:"))
    print(f"{stage:<22} rss {rss:6.0f} MiB  anon {anon:5.0f}  file {file:5.0f}  peak {peak:6.0f}")


def _params(family: str) -> dict:
    from bridge.benchmarks.sumo import HIGHWAY_400

    return dict(HIGHWAY_400) if family == "highway" else {}


def full(family: str, duration: float) -> None:
    import libsumo  # noqa: F401  (a run imports it when SUMO starts)

    from bridge.benchmarks.engine import highway_frame
    from bridge.live.bus import open_bus
    from bridge.live.options import LiveOptions
    from bridge.live.sink import zenoh_sink_factory
    from bridge.sim.allocator import retain_freed_heap
    from bridge.sim.run import execute_run
    from bridge.sim.spec import RunSpec
    from risknet.engine import score_frame

    retain_freed_heap()
    _line("full: imports")
    score_frame(highway_frame(50))
    _line("full: kernels loaded")
    options = LiveOptions()
    bus = open_bus(options)
    _line("full: Zenoh open")
    out = Path(tempfile.mkdtemp()) / "data"
    spec = RunSpec(family, params=_params(family), seed=1, duration=duration, out=out)
    execute_run(spec, sinks=[zenoh_sink_factory(bus, options)])
    bus.close()
    _line("full: end of the run")


def bare(family: str, duration: float) -> None:
    import sumo_scenarios
    from bridge.sim.session import SumoSession, build_sumo_command

    _line("bare: imports")
    built = sumo_scenarios.build(family, _params(family), 1, duration, tempfile.mkdtemp())
    command = build_sumo_command(
        net_file=built.net_file, route_files=built.route_files,
        additional_files=built.additional_files, scenario_options=built.sumo_options,
        step_length=0.1, seed=1, duration=duration,
    )  # fmt: skip
    session = SumoSession(command)
    session.start()
    while session.last_time + 0.05 < duration:
        session.step()
    session.close()
    _line("bare: end of the run")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--family", default="highway")
    parser.add_argument("--mode", choices=("both", "full", "bare"), default="both")
    args = parser.parse_args()
    if args.mode == "both":  # each in a fresh process: memory is per process
        for mode in ("full", "bare"):
            subprocess.run([sys.executable, __file__, "--mode", mode, "--family", args.family,
                            "--duration", str(args.duration)], check=True)  # fmt: skip
        return
    (full if args.mode == "full" else bare)(args.family, args.duration)


if __name__ == "__main__":
    main()
