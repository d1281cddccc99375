"""The dashboard benchmark's arithmetic on the page's draw log, by hand."""

from bridge.benchmarks.dashboard import draw_rate


def test_draw_rate_counts_distinct_steps_over_the_pages_clock():
    # [ms on the page's clock, step, agents drawn]; step 2 drawn twice (a redraw)
    draws = [[1000.0, 1, 380], [1100.0, 2, 380], [1150.0, 2, 380], [1200.0, 3, 382]]
    # 3 distinct steps over 0.2 s: 2 intervals / 0.2 s = 10 updates/s
    assert draw_rate(draws) == {"updates_per_s": 10.0, "steps_drawn": 3, "agents_median": 380}
    assert draw_rate([[5.0, 7, 1]])["updates_per_s"] == 0.0
