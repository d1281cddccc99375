"""The bench's ratios are paired: each repeat's own ratio (its modes ran back to back),
then the median; a slow spell that hits one run of one repeat does not decide it."""

import pytest

from bridge.benchmarks import families, sumo


def _canned(rates):
    """``measure`` returning the given vehicle-steps/s, in call order."""
    queue = list(rates)

    def measure(mode, *args, **kwargs):
        rate = queue.pop(0)
        return {"vehicle_steps_per_s": rate, "agent_steps": 1000, "steps": 10, "pairs": 50,
                "peak_rss_mb": 100.0, "mode": mode}  # fmt: skip

    return measure


def test_compare_takes_the_median_of_each_repeats_own_ratio_and_difference(monkeypatch):
    # repeats of (bare, ssm, full): the first repeat's full run met a slow spell
    rates = [1000, 800, 300, 1000, 800, 850, 500, 400, 420]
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
    monkeypatch.setattr(families, "measure", _canned([1000, 600, 1000, 300, 500, 310]))
    out = families.ratio_by_family(10.0, 3, families=("roundabout",))
    assert out["e2e_ratio_by_family_per_repeat"]["roundabout"] == [0.6, 0.3, 0.62]
    assert out["e2e_ratio_by_family"]["roundabout"] == 0.6
