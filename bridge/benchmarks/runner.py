"""``risknet bench``: every performance figure of the service in one invocation.

Sections (each a function in ``bridge.benchmarks``; each figure is a median,
and every ratio compares two things measured in this same invocation,
alternating, because these machines are shared and noisy):

- ``engine``: pairs/s of the field alone and of all measures on a dense
  1000-agent frame (about 1 M ordered pairs), compiled path and numpy
  reference, one core;
- ``scaling``: one step (neighbours + all measures) at highway density for
  1k..10k agents, ``step_ms_10k_agents`` and the log-log ``scaling_exponent``;
- ``sumo``: ``risknet run`` (all measures, Parquet, Zenoh) against bare
  libsumo stepping with the same subscriptions and against SUMO's SSM device,
  same scenario, demand, seed and length (``e2e_ratio_vs_bare``,
  ``ssm_speedup``, memory);
- ``zenoh``: publish-to-decode latency of a 10k-pair step to a subscriber in
  another process, and the run throughput with a subscriber that sleeps in
  its handler over the throughput with none;
- ``campaign``: 4-run campaign wall time with 1 worker over 2 workers;
- ``predict``: trajectory-predictor inference for a 200-agent step;
- ``forecast``: runs with risk forecasting (learned, cv) against bare stepping on
  the ~380-vehicle highway, and one forecast step of 1,000 agents;
- ``replay``: ``risknet replay`` of a highD-sized recording (25 Hz, ~60 vehicles in
  view) on one core, as recording seconds per wall second;
- ``dashboard``: the ~380-vehicle highway drawn in headless Chromium (updates/s),
  and the run's speed with the browser stopped over with it drawing;
- ``control``: the scoring service's round trip for a 200-agent frame, lock-step
  control over free-running on the ~380-vehicle highway, and the lag of
  ``--realtime 1`` over a 60 s run (``bridge.benchmarks.control``);
- ``families``: every family at its defaults against bare stepping
  (``e2e_ratio_by_family``) and the start of a one-step ``risknet run`` to its
  exit (``first_step_s``);
- ``city``: the city with ~5,000 road users at once, bare, SSM and full
  (``city_vehicles_per_step``, ``city_step_ms_*``, what each adds per
  vehicle-step), and, in the full bench only, with ~10,000 (``city_10k_*``).

``--quick`` shortens every section (the city section still steps 5,000 vehicles for 20 s:
minutes on 2 cores).
"""

from __future__ import annotations

import os
import platform
import time
import traceback
from collections.abc import Callable
from datetime import UTC, datetime

SECTIONS = (
    "engine", "scaling", "sumo", "zenoh", "campaign", "predict", "forecast", "replay",
    "dashboard", "control", "families", "city",
)  # fmt: skip

# Keys every full report carries (the performance issue's contract).
REQUIRED_KEYS = (
    "field_pairs_per_s", "all_measures_pairs_per_s", "step_ms_10k_agents", "scaling_exponent",
    "e2e_ratio_vs_bare", "ssm_speedup", "zenoh_p50_ms", "zenoh_p99_ms", "slow_subscriber_ratio",
    "campaign_speedup_2w",
    "e2e_ratio_by_family", "city_vehicles_per_step", "city_step_ms_full", "city_step_ms_bare",
)  # fmt: skip


def _machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "system": platform.platform()}  # fmt: skip


def _engine(quick: bool) -> dict:
    from bridge.benchmarks.engine import pairs_per_second

    return pairs_per_second(n=1000, repeats=3 if quick else 7)


def _scaling(quick: bool) -> dict:
    from bridge.benchmarks.engine import scaling

    return scaling(sizes=(1000, 2000, 5000, 10000), repeats=2 if quick else 5)


def _sumo(quick: bool) -> dict:
    from bridge.benchmarks.sumo import compare

    # 9 alternating repeats: one invocation's five repeats spread over 0.63-0.94 (and
    # 0.70-1.22) in e2e ratio on this shared machine, and what risknet adds per
    # vehicle-step, a few us, is the difference of two such rates. 60 s simulated in
    # the quick bench too: with 10 s, start-up decided what risknet and SSM add.
    return compare(duration=60.0, repeats=1 if quick else 9)


def _zenoh(quick: bool) -> dict:
    from bridge.benchmarks import zenoh

    lat = zenoh.latency(messages=40 if quick else 200)
    thr = zenoh.throughput(seconds=1.5 if quick else 3.0, small_seconds=1.0 if quick else 2.0)
    # The full run uses the e2e highway (~380 vehicles, ~10 s of wall time a 40 s
    # run): on the default highway a 60 s run lasted ~2.5 s, start-up included, and
    # the ratio swung 0.76-1.10 between invocations of the same code. Five pairs,
    # not three: single pairs of the same code read 0.88-1.21 (six pairs, 1.016
    # overall), and three-pair medians 0.81-1.04.
    from bridge.benchmarks.sumo import HIGHWAY_400, param_args

    slow = zenoh.slow_subscriber(
        duration=10.0 if quick else 40.0,
        repeats=1 if quick else 5,
        extra_args=() if quick else tuple(param_args(HIGHWAY_400)),
    )
    slow.pop("runs", None)  # per-run details: too long for the report
    return {
        "zenoh_p50_ms": lat["handoff_to_decoded_ms"]["p50"],
        "zenoh_p99_ms": lat["handoff_to_decoded_ms"]["p99"],
        "slow_subscriber_ratio": slow["ratio_slow_over_none"],
        "slow_subscriber_cpu_ratio": slow["cpu_ratio_slow_over_none"],
        "zenoh_10k_pair_steps_per_s": thr["decoded_steps_per_s"],
        "zenoh_small_messages_per_s": thr.get("small_received_per_s"),
        "zenoh_latency": lat,
        "zenoh_throughput": thr,
        "zenoh_slow_subscriber": slow,
    }


def _campaign(quick: bool) -> dict:
    from bridge.benchmarks.campaign import campaign_speedup

    return campaign_speedup(duration=5.0 if quick else 60.0)


def _predict(quick: bool) -> dict:
    from bridge.benchmarks.predict import predict_latency

    return predict_latency(repeats=5 if quick else 20)


def flatten_for_table(report: dict) -> list[tuple[str, str]]:
    rows = []
    for key, value in report.items():
        if key in ("errors", "machine", "section_wall_s") or isinstance(value, dict | list):
            continue
        rows.append((key, f"{value:,.3f}" if isinstance(value, float) else str(value)))
    return rows


def _forecast(quick: bool) -> dict:
    from bridge.benchmarks.forecast import forecast_runs, forecast_step_ms

    return {
        **forecast_runs(duration=10.0 if quick else 60.0, repeats=1 if quick else 3),
        **forecast_step_ms(repeats=2 if quick else 5),
    }


def _replay(quick: bool) -> dict:
    from bridge.benchmarks.replay import replay_speed

    return replay_speed(duration_s=20.0 if quick else 60.0, repeats=1 if quick else 3)


def _dashboard(quick: bool) -> dict:
    from bridge.benchmarks.dashboard import dashboard_rates

    return dashboard_rates(duration=10.0 if quick else 40.0, repeats=1 if quick else 3)


def _control(quick: bool) -> dict:
    from bridge.benchmarks import control

    return {
        **control.serve_round_trip(queries=100 if quick else 500),
        **control.lockstep_ratio(duration=5.0 if quick else 40.0, repeats=1 if quick else 3),
        **control.realtime_lag(duration=5.0 if quick else 60.0),
    }


def _families(quick: bool) -> dict:
    from bridge.benchmarks.families import first_step_s, ratio_by_family

    # 300 s simulated: a small scene's bare run of 60 s lasts ~0.5 s, about what the
    # full run's start-up (kernel loading) takes, so start-up would weigh as much as
    # the steps (docs/performance.md, "Small scenes"). Nine alternating pairs: a small
    # scene's pair takes seconds, and on the shared host one invocation's five pairs
    # spread over 0.41-0.86 (the roundabout) or 0.44-0.71 (the intersection), so the
    # median of five moved with which pairs a busy spell hit
    return {
        **ratio_by_family(duration=60.0 if quick else 300.0, repeats=1 if quick else 9),
        **first_step_s(repeats=3),
    }


def _city(quick: bool) -> dict:
    from bridge.benchmarks.families import CITY_10K, city_at_scale

    # SUMO itself steps 5,000 vehicles in ~0.25 s on the 2-core machine, so a 60 s
    # run takes minutes: the quick bench runs 20 s (its added-us figures are then
    # start-up heavy; the >= 60 s ones are the full bench's). Three repeats, not two:
    # the median of two is their mean, and one run slowed by the shared host halved
    # the figure (docs/performance.md, "The bench after the changes")
    out = city_at_scale(duration=20.0 if quick else 60.0, repeats=1 if quick else 3)
    if not quick:
        out.update(city_at_scale(duration=20.0, repeats=1, params=CITY_10K, prefix="city_10k"))
    return out


_RUNNERS: dict[str, Callable[[bool], dict]] = {
    "engine": _engine,
    "scaling": _scaling,
    "sumo": _sumo,
    "zenoh": _zenoh,
    "campaign": _campaign,
    "predict": _predict,
    "forecast": _forecast,
    "replay": _replay,
    "dashboard": _dashboard,
    "control": _control,
    "families": _families,
    "city": _city,
}


def run_bench(quick: bool = False, only: tuple[str, ...] = (), on_section=None) -> dict:
    """Run the sections (all, or ``only``) and return one flat JSON-ready report."""
    report: dict = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": _machine(),
        "quick": quick,
        "section_wall_s": {},
        "errors": {},
    }
    from bridge.benchmarks.sumo import compile_bytecode

    # every section's child processes then read it, as a warm installation's do
    report["bytecode_written"] = compile_bytecode()
    for name in only or SECTIONS:
        if on_section is not None:
            on_section(name)
        t0 = time.perf_counter()
        try:
            report.update(_RUNNERS[name](quick))
        except Exception as exc:  # a broken section must not hide the others
            report["errors"][name] = f"{type(exc).__name__}: {exc}"
            report["errors"][f"{name}_traceback"] = traceback.format_exc(limit=3)
        report["section_wall_s"][name] = round(time.perf_counter() - t0, 1)
    report["missing_keys"] = [k for k in REQUIRED_KEYS if k not in report] if not only else []
    return report


# Targets of the performance issue: (key, comparison, value).
TARGETS = (
    ("field_pairs_per_s", ">=", 30e6),
    ("all_measures_pairs_per_s", ">=", 10e6),
    ("step_ms_10k_agents", "<=", 100.0),
    ("scaling_exponent", "<=", 1.2),
    ("e2e_ratio_vs_bare", ">=", 0.8),
    ("slow_subscriber_ratio", ">=", 0.95),
    ("zenoh_p99_ms", "<=", 50.0),
    ("predict_ms_200_agents", "<=", 50.0),
    ("forecast_learned_ratio_vs_bare", ">=", 0.5),
    ("forecast_cv_ratio_vs_bare", ">=", 0.75),
    ("forecast_step_ms_1000_agents", "<=", 150.0),
    ("replay_realtime_factor", ">=", 20.0),
    ("dashboard_updates_per_s", ">=", 10.0),
    ("dashboard_paused_browser_ratio", ">=", 0.95),
    ("serve_p50_ms", "<=", 5.0),
    ("serve_p99_ms", "<=", 20.0),
    ("serve_frames_per_s", ">=", 200.0),
    ("lockstep_ratio", ">=", 0.7),
    ("realtime_max_lag_ms", "<=", 50.0),
    # the traffic-scale issue: ssm_speedup >= 3 cannot hold (a co-simulation is not
    # faster than bare SUMO), so what each adds to bare stepping is compared instead
    ("e2e_ratio_highway", ">=", 0.85),
    ("e2e_ratio_intersection", ">=", 0.6),
    ("e2e_ratio_roundabout", ">=", 0.6),
    ("e2e_ratio_city", ">=", 0.6),
    ("city_e2e_ratio_vs_bare", ">=", 0.8),
    ("full_over_ssm_added", "<=", 1 / 3),
    ("city_full_over_ssm_added", "<=", 1 / 3),
    ("full_over_bare_memory", "<=", 2.0),
    ("full_over_bare_memory_highway", "<=", 2.0),
    ("full_over_bare_memory_intersection", "<=", 2.0),
    ("full_over_bare_memory_roundabout", "<=", 2.0),
    ("full_over_bare_memory_city", "<=", 2.0),
    ("city_full_over_bare_memory", "<=", 2.0),
    ("first_step_s", "<=", 1.0),
)


def target_rows(report: dict) -> list[tuple[str, object, str, str]]:
    rows = []
    for key, op, value in TARGETS:
        got = report.get(key)
        if got is None:
            rows.append((key, "-", f"{op} {value:g}", "not measured"))
            continue
        ok = got >= value if op == ">=" else got <= value
        rows.append((key, got, f"{op} {value:g}", "met" if ok else "MISSED"))
    return rows
