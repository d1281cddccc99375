"""The report's definitions on hand-made tiny tables: episodes, equal-FAR thresholds,
detection and lead time, AUC and AP."""

import numpy as np
import pytest

from bridge.report.alarms import (
    EpisodeHistogram,
    PairSeries,
    count_episodes,
    detect,
    episode_starts,
    join_steps,
    pair_series,
    preceding_max,
    window_maxima,
)
from bridge.report.measures import BELOW_ZERO, resolve_measures, risk_scores
from bridge.report.ranking import average_precision, roc_auc, roc_curve


def series_of(steps_by_pair: dict[int, list[int]], scores_by_pair: dict[int, list[float]]):
    """A PairSeries at 0.1 s steps from {pair key: steps} and {pair key: scores}."""
    keys = np.concatenate([[k] * len(v) for k, v in steps_by_pair.items()]).astype(np.int64)
    steps = np.concatenate(list(steps_by_pair.values())).astype(np.int64)
    scores = np.concatenate(list(scores_by_pair.values())).astype(np.float64)
    return PairSeries(keys, steps, steps * 0.1, {"m": scores})


def test_join_steps_bridges_gaps_under_one_second():
    # k steps apart: k - 1 steps without alarm between; joined while (k - 1) dt < 1 s
    assert join_steps(0.1) == 10
    assert join_steps(0.3) == 4  # 3 x 0.3 = 0.9 s joined, 4 x 0.3 = 1.2 s not
    assert join_steps(0.5) == 2
    assert join_steps(1.0) == 1
    assert join_steps(2.0) == 1


def test_episodes_join_across_gaps_under_one_second():
    # alarm steps of one pair at 0.1 s: 0-4, then a 0.5 s gap (steps 5-9), 10-12, then
    # exactly 1.0 s without alarm (13-22), 23, then 0.9 s (24-32), 33
    alarm_steps = [0, 1, 2, 3, 4, 10, 11, 12, 23, 33]
    steps = np.arange(40)
    alarm = np.isin(steps, alarm_steps)
    key = np.zeros(40, np.int64)
    starts = episode_starts(key, steps, alarm, join_steps(0.1))
    assert steps[starts].tolist() == [0, 23]  # 0-12 joined (0.5 s), 23 new (1.0 s), 33 joined
    # another pair's alarm right after does not join this pair's episode
    key2 = np.concatenate([key, np.ones(3, np.int64)])
    steps2 = np.concatenate([steps, [34, 35, 36]])
    alarm2 = np.concatenate([alarm, [True, False, True]])
    assert episode_starts(key2, steps2, alarm2, 10).size == 3
    # unscored steps count as steps without alarm: the same rule on the step numbers
    sparse = series_of({7: [0, 5, 16]}, {7: [1.0, 1.0, 1.0]})
    assert count_episodes(sparse, "m", 1.0, 10) == 2  # 0 and 5 join; 16 is 1.0 s after 5


def test_pair_series_folds_both_orders_into_the_more_dangerous():
    ego = np.array([1, 2, 1, 3])
    other = np.array([2, 1, 2, 1])
    step = np.array([0, 0, 1, 1])
    risk = {"m": np.array([0.5, 2.0, 1.0, -np.inf])}
    s = pair_series(ego, other, step, step * 0.1, risk)
    assert s.size == 3
    assert s.risk["m"].tolist() == [2.0, 1.0, -np.inf]  # (1,2)@0, (1,2)@1, (1,3)@1


def test_risk_scores_orient_every_measure_and_rss_needs_both_margins():
    measures = {m.name: m for m in resolve_measures(["ttc", "field", "rss"])}
    columns = {
        "ttc": np.array([2.0, np.nan, np.inf]),
        "field": np.array([5.0, 0.0, 1.0]),
        "rss_lon_margin": np.array([-1.0, -1.0, 2.0]),
        "rss_lat_margin": np.array([-0.5, 3.0, -1.0]),
    }
    assert risk_scores(columns, measures["ttc"]).tolist() == [-2.0, -np.inf, -np.inf]
    assert risk_scores(columns, measures["field"]).tolist() == [5.0, 0.0, 1.0]
    rss = measures["rss"]
    alarm = risk_scores(columns, rss) >= rss.threshold_score(BELOW_ZERO)
    assert alarm.tolist() == [True, False, False]  # both margins < 0 only in the first row
    zero = {"rss_lon_margin": np.array([0.0]), "rss_lat_margin": np.array([-1.0])}
    assert not (risk_scores(zero, rss) >= rss.threshold_score(BELOW_ZERO)).any()


def brute_force_episodes(series: PairSeries, threshold: float, join: int) -> int:
    """Episodes counted pair by pair, step by step: the definition written plainly."""
    total = 0
    for key in np.unique(series.key):
        rows = series.key == key
        last = None
        for step, score in zip(series.step[rows], series.risk["m"][rows], strict=True):
            if score >= threshold:
                if last is None or step - last > join:
                    total += 1
                last = step
    return total


def random_series(seed: int) -> PairSeries:
    rng = np.random.default_rng(seed)
    keys, steps = [], []
    for key in range(8):
        scored = np.sort(rng.choice(200, size=rng.integers(20, 120), replace=False))
        keys.append(np.full(scored.size, key))
        steps.append(scored)
    key, step = np.concatenate(keys), np.concatenate(steps)
    score = np.round(rng.normal(size=key.size).cumsum() % 5, 1)  # ties, plateaus
    return PairSeries(key.astype(np.int64), step.astype(np.int64), step * 0.1, {"m": score})


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_episode_histogram_counts_exactly_at_every_edge(seed):
    series = random_series(seed)
    hist = EpisodeHistogram()
    hist.add(series, "m", 10)
    edges, episodes = hist.episodes_at_edges()
    for threshold in (0.0, 0.5, 1.0, 2.5, 4.0, 4.9, 6.0):
        k = np.searchsorted(edges, threshold)
        assert edges[k] == pytest.approx(threshold, rel=3e-3, abs=1e-30)
        assert episodes[k] == brute_force_episodes(series, edges[k], 10)
    # and the closed form behind it, step by step
    before = preceding_max(series.key, series.step, series.risk["m"], 10)
    theta = 2.5
    starts = (series.risk["m"] >= theta) & (before < theta)
    assert starts.sum() == brute_force_episodes(series, theta, 10)


def test_equal_far_threshold_matches_the_reference_count():
    # pair 0 rises through 1, 2, 3, 4 with 2 s pauses (4 separate steps); pair 1 stays
    # at 2.5 for 3 steps; thresholds: > 4 -> 0 episodes, (3, 4] -> 1, (2.5, 3] -> 2, ...
    series = series_of({0: [0, 20, 40, 60], 1: [0, 1, 2]}, {0: [1, 2, 3, 4], 1: [2.5] * 3})
    hist = EpisodeHistogram()
    hist.add(series, "m", 10)
    for target, (lo, hi) in {1: (3.0, 4.0), 2: (2.5, 3.0), 3: (2.0, 2.5), 4: (1.0, 2.0)}.items():
        threshold, episodes = hist.matching_threshold(target)
        assert episodes == target
        assert lo < threshold <= hi * (1 + 3e-3)  # the most permissive edge in the range
        assert count_episodes(series, "m", threshold, 10) == target
    threshold, episodes = hist.matching_threshold(0)
    assert episodes == 0 and 4.0 < threshold < 4.1  # just above everything seen
    assert hist.matching_threshold(5.0)[1] == 5  # every step of pair 0 + pair 1 at <= 1
    assert hist.matching_threshold(2.2)[1] == 2  # the closest count


def test_detection_lead_time_and_steadiness():
    # a pair scored every 0.1 s from 0 to 10 s; start 5 s, conflict 8 s
    time = np.round(np.arange(101) * 0.1, 10)
    step = np.arange(101)
    score = np.zeros(101)
    score[30:35] = 1.0  # alarm at 3.0-3.4 s: before start - 1 s, does not count
    score[45:60] = 1.0  # 4.5-5.9 s
    score[65:81] = 1.0  # 6.5-8.0 s: a 0.5 s gap (joined)
    d = detect(time, step, score, 1.0, 5.0, 8.0, 0.1, 10)
    assert d.detected and d.lead_time_s == pytest.approx(3.5)  # first alarm at 4.5 s
    assert d.steady_share == pytest.approx(31 / 36)  # 15 + 16 alarm steps of 4.5..8.0 s
    assert d.episodes == 1
    score[60:65] = 0.0
    score[55:70] = 0.0  # now a 1.5 s gap: two episodes
    d = detect(time, step, score, 1.0, 5.0, 8.0, 0.1, 10)
    assert d.episodes == 2
    late = np.zeros(101)
    late[80] = 1.0  # only at the conflict itself: lead time 0
    assert detect(time, step, late, 1.0, 5.0, 8.0, 0.1, 10).lead_time_s == 0.0
    after = np.zeros(101)
    after[81:] = 1.0  # only after the conflict: missed
    assert not detect(time, step, after, 1.0, 5.0, 8.0, 0.1, 10).detected


def test_negative_windows_are_consecutive_per_pair():
    s = series_of({0: [5, 6, 7, 8, 9, 10, 11], 1: [0, 2]}, {0: [1, 5, 2, 3, 0, 9, 4], 1: [7, 8]})
    assert window_maxima(s, "m", 3).tolist() == [5, 9, 4, 8]  # from each pair's first step


def test_roc_auc_and_average_precision_on_a_known_case():
    pos = np.array([0.9, 0.8, 0.4])
    neg = np.array([0.7, 0.5, 0.3, 0.2, -np.inf])
    # pairs ranked: 0.9 > all 5, 0.8 > all 5, 0.4 > 3 of 5: AUC = 13 / 15
    assert roc_auc(pos, neg) == pytest.approx(13 / 15)
    # ranked: + + - - + ...: precision at the positives 1, 1, 3/5; recall steps of 1/3
    assert average_precision(pos, neg) == pytest.approx((1 + 1 + 3 / 5) / 3)
    # ties count one half, as in scikit-learn
    assert roc_auc(np.array([1.0]), np.array([1.0, 0.0])) == pytest.approx(0.75)
    assert average_precision(np.array([1.0]), np.array([1.0, 0.0])) == pytest.approx(0.5)
    fpr, tpr = roc_curve(pos, neg)
    assert (fpr[0], tpr[0], fpr[-1], tpr[-1]) == (0.0, 0.0, 1.0, 1.0)
    assert np.isnan(roc_auc(pos, np.array([])))


def test_a_forecast_measures_steady_share_counts_its_own_steps():
    # risk_forecast is computed every 0.2 s of a 0.1 s run (NaN between: never in
    # alarm). In alarm at every forecast from 6 s to the conflict at 8 s, it is as
    # steady as a measure can be; counted over 0.1 s steps it read about one half.
    from bridge.report.collect import EventTrace
    from bridge.report.summary import _detections

    time = np.round(np.arange(101) * 0.1, 10)
    step = np.arange(101)
    forecast = np.full(101, -np.inf)
    forecast[60:81:2] = 1.0
    every = np.where(time >= 6.0 - 1e-9, 1.0, 0.0)
    trace = EventTrace(kind="cut_in", scenario="highway", run_id="r", event_id="e", actor="a",
                       target="b", start_time=5.0, conflict_time=8.0, end_time=9.0, min_ttc=1.0,
                       step_length_s=0.1, time=time, step=step,
                       risk={"risk_forecast": forecast, "ttc": every})  # fmt: skip
    (d,) = _detections([trace], "risk_forecast", 1.0)
    assert d.detected and d.lead_time_s == pytest.approx(2.0)
    assert d.steady_share == pytest.approx(1.0)  # 11 of the 11 forecasts in 6.0..8.0 s
    (d,) = _detections([trace], "ttc", 1.0)  # a measure of every step: 21 of 21 steps
    assert d.steady_share == pytest.approx(1.0)


@pytest.mark.parametrize("conflict", [7.9, 8.1, 12.3, 12.5, 12.7])
def test_a_conflict_between_two_forecasts_adds_no_step_to_the_steady_share(conflict):
    # The forecast grid is 0.2 s; a conflict on an odd tenth lies between two of its
    # steps. In alarm at every forecast from 6 s on, the share is 1 whatever the tenth.
    from bridge.report.alarms import detect

    time = np.round(np.arange(200) * 0.1, 10)
    step = np.arange(200)
    forecast = np.full(200, -np.inf)
    forecast[60::2] = 1.0
    d = detect(time, step, forecast, 1.0, 5.0, conflict, 0.2, 1)
    assert d.detected and d.lead_time_s == pytest.approx(conflict - 6.0)
    assert d.steady_share == pytest.approx(1.0)
