"""``risknet dashboard`` measured with real processes: a run, the dashboard, Chromium.

:func:`dashboard_rates` runs the ~380-vehicle benchmark highway (``HIGHWAY_400``)
publishing to a dashboard (another process) with a headless Chromium page open
on it, and measures:

- ``dashboard_updates_per_s``: distinct steps the page drew per second while
  the run published (the page's own clock, first to last draw);
- ``dashboard_paused_browser_ratio``: the run's steps/s with the browser
  stopped (SIGSTOP to all its processes, the worst slow browser) over its
  steps/s with the browser drawing; and both over a run that nobody watches
  (``..._over_nobody_ratio``). Runs rotate (drawing, paused, nobody, ...) in
  fresh processes, medians, like the slow-subscriber ratio
  (``bridge.benchmarks.zenoh``). The dashboard drops the frames a stopped
  page cannot take (``frames_dropped_while_paused``).

The runs publish with ``--zenoh-budget`` ``budget`` (default 1: every step),
so the page can be offered every step; everything stays on 127.0.0.1.
"""

from __future__ import annotations

import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import urllib.request
from pathlib import Path

from bridge.benchmarks.browser import Chromium
from bridge.benchmarks.sumo import HIGHWAY_400, param_args


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Dashboard:
    """``risknet dashboard --listen ENDPOINT`` in another process."""

    def __init__(self, zenoh_endpoint: str) -> None:
        command = [sys.executable, "-m", "bridge.cli", "dashboard", "--listen", zenoh_endpoint]
        command += ["--http", "127.0.0.1:0"]
        self.proc = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        line = self.proc.stdout.readline()  # printed once the page can be loaded
        if "http://" not in line:
            self.proc.kill()
            raise RuntimeError(f"risknet dashboard did not start: {line}{self.proc.stderr.read()}")
        self.url = line.split()[2]

    def stats(self) -> dict:
        with urllib.request.urlopen(self.url + "api/stats", timeout=10) as response:
            return json.loads(response.read())

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()


def _run(run_id: str, out: Path, endpoint: str | None, duration: float, budget: float) -> dict:
    import pyarrow.parquet as pq

    command = [sys.executable, "-m", "bridge.cli", "run", "highway", *param_args(HIGHWAY_400)]
    command += ["--duration", str(duration), "--out", str(out), "--run-id", run_id]
    # endpoint None: a run that nobody watches (it listens on a free port, alone)
    zenoh = ["--connect", endpoint] if endpoint else ["--listen", f"tcp/127.0.0.1:{_free_port()}"]
    command += ["--no-progress", *zenoh, "--zenoh-budget", str(budget)]
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log)
        _, status, usage = os.wait4(proc.pid, 0)
        if os.waitstatus_to_exitcode(status) != 0:
            log.seek(0)
            raise RuntimeError(f"risknet run failed: {log.read()[-2000:]}")
    row = next(r for r in pq.read_table(out / "runs.parquet").to_pylist() if r["run_id"] == run_id)
    cpu_s = usage.ru_utime + usage.ru_stime
    return {
        "steps": row["steps"],
        "steps_per_s": round(row["steps"] / row["wall_time_s"], 2),
        "steps_per_cpu_s": round(row["steps"] / cpu_s, 2),
    }


def draw_rate(draws: list) -> dict:
    """Distinct steps drawn per second of the page's clock, and the agents drawn."""
    steps = {}
    for t_ms, step, agents in draws:
        steps.setdefault(step, (t_ms, agents))
    times = sorted(t for t, _ in steps.values())
    span_s = (times[-1] - times[0]) / 1e3 if len(times) > 1 else 0.0
    agents = [a for _, a in steps.values()]
    return {
        "updates_per_s": round((len(times) - 1) / span_s, 2) if span_s > 0 else 0.0,
        "steps_drawn": len(times),
        "agents_median": statistics.median(agents) if agents else 0,
    }


def dashboard_rates(duration: float = 40.0, repeats: int = 3, budget: float = 1.0) -> dict:
    """The draw rate and the paused-browser ratio (module docstring)."""
    cases = ["drawing", "paused", "nobody"]
    order: list[str] = []
    for r in range(repeats):  # rotated, so that drift on a shared machine hits all alike
        order += cases[r % 3 :] + cases[: r % 3]
    runs: dict[str, list[dict]] = {case: [] for case in cases}
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with tempfile.TemporaryDirectory(prefix="risknet-bench-dash-") as tmp:
        dash = _Dashboard(endpoint)
        try:
            with Chromium(width=1280, height=800) as browser:
                for n, case in enumerate(order):
                    run_id = f"bench-dash-{case}-{n}"
                    if case == "nobody":
                        run = _run(run_id, Path(tmp) / f"data-{n}", None, duration, budget)
                        runs[case].append(run)
                        continue
                    browser.navigate(f"{dash.url}?run={run_id}")
                    # the page asks for the run on its websocket as soon as it is open
                    browser.wait_for("window.__risknet.state.ws.readyState === 1", 30)
                    if case == "paused":
                        browser.pause()
                    try:
                        result = _run(run_id, Path(tmp) / f"data-{n}", endpoint, duration, budget)
                    finally:
                        if case == "paused":
                            browser.resume()
                    if case == "drawing":
                        result.update(draw_rate(browser.evaluate("window.__risknet.draws")))
                    page = next(p for p in dash.stats()["pages"] if p["run"] == run_id)
                    result.update(frames_sent=page["sent"], frames_dropped=page["dropped"])
                    runs[case].append(result)
        finally:
            dash.stop()

    def med(case: str, figure: str) -> float:
        return statistics.median(r[figure] for r in runs[case])

    return {
        "dashboard_updates_per_s": med("drawing", "updates_per_s"),
        "dashboard_agents_drawn": med("drawing", "agents_median"),
        "dashboard_paused_browser_ratio": round(
            med("paused", "steps_per_s") / med("drawing", "steps_per_s"), 4
        ),
        "dashboard_paused_browser_cpu_ratio": round(
            med("paused", "steps_per_cpu_s") / med("drawing", "steps_per_cpu_s"), 4
        ),
        # against a run nobody watches: what watching costs at all (the run encodes and
        # sends every step at budget 1, and the dashboard and browser share the cores)
        "dashboard_paused_over_nobody_ratio": round(
            med("paused", "steps_per_s") / med("nobody", "steps_per_s"), 4
        ),
        "dashboard_drawing_over_nobody_ratio": round(
            med("drawing", "steps_per_s") / med("nobody", "steps_per_s"), 4
        ),
        "dashboard": {
            "duration_s": duration,
            "repeats": repeats,
            "zenoh_budget": budget,
            "frames_dropped_while_paused": [r["frames_dropped"] for r in runs["paused"]],
            "frames_sent_while_paused": [r["frames_sent"] for r in runs["paused"]],
            "runs": runs,
        },
    }
