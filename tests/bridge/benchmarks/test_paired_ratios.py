"""The bench's ratios are paired: each repeat's own ratio (its modes ran back to back),
then the median; a slow spell that hits one run of one repeat does not decide it."""

import pytest

from bridge.benchmarks import families, sumo


def _canned(rates, calls=None):
    """``measure`` returning the given vehicle-steps/s of each mode, in that mode's call
    order; ``calls`` records the modes in the order they were run."""
    queues = {mode: list(values) for mode, values in rates.items()}

    def measure(mode, *args, **kwargs):
        if calls is not None:
            calls.append(mode)
        rate = queues[mode].pop(0)
        return {"vehicle_steps_per_s": rate, "agent_steps": 1000, "steps": 10, "pairs": 50,
                "peak_rss_mb": 100.0, "mode": mode}  # fmt: skip

    return measure


def test_compare_takes_the_median_of_each_repeats_own_ratio_and_difference(monkeypatch):
    # three repeats of each mode: the first repeat's full run met a slow spell
    rates = {"bare": [1000, 1000, 500], "ssm": [800, 800, 400], "full": [300, 850, 420]}
    monkeypatch.setattr(sumo, "measure", _canned(rates))
    out = sumo.compare("intersection", {}, 1, 10.0, 0.1, 3, ("bare", "ssm", "full"))
    assert out["e2e_ratio_per_repeat"] == [0.3, 0.85, 0.84]
    assert out["e2e_ratio_vs_bare"] == 0.84  # the ratio of the medians: 420 / 1000
    # added us per vehicle-step, per repeat: 1e6 (1/mode - 1/bare)
    full = sorted([1e6 * (1 / 300 - 1 / 1000), 1e6 * (1 / 850 - 1 / 1000),
                   1e6 * (1 / 420 - 1 / 500)])  # fmt: skip
    ssm = sorted([1e6 * (1 / 800 - 1 / 1000)] * 2 + [1e6 * (1 / 400 - 1 / 500)])
    assert out["full_added_us_per_vehicle_step"] == pytest.approx(full[1], abs=0.01)
    assert out["ssm_added_us_per_vehicle_step"] == pytest.approx(ssm[1], abs=0.01)


def test_families_take_the_median_of_each_pairs_ratio(monkeypatch):
    rates = {"bare": [1000, 1000, 500], "full": [600, 300, 310]}
    monkeypatch.setattr(families, "measure", _canned(rates))
    out = families.ratio_by_family(10.0, 3, families=("roundabout",))
    assert out["e2e_ratio_by_family_per_repeat"]["roundabout"] == [0.6, 0.3, 0.62]
    assert out["e2e_ratio_by_family"]["roundabout"] == 0.6


def test_a_repeats_runs_go_in_turn_forwards_then_backwards(monkeypatch):
    # a repeat's later runs tend to be faster: a fixed order would favour the last mode
    calls: list[str] = []
    rates = {mode: [1000] * 3 for mode in ("bare", "ssm", "full")}
    monkeypatch.setattr(sumo, "measure", _canned(rates, calls))
    sumo.compare("intersection", {}, 1, 10.0, 0.1, 3, ("bare", "ssm", "full"))
    assert calls == ["bare", "ssm", "full", "full", "ssm", "bare", "bare", "ssm", "full"]
    calls.clear()
    rates = {mode: [1000] * 4 for mode in ("bare", "full")}
    monkeypatch.setattr(families, "measure", _canned(rates, calls))
    families.ratio_by_family(10.0, 4, families=("roundabout",))
    assert calls == ["bare", "full", "full", "bare", "bare", "full", "full", "bare"]
