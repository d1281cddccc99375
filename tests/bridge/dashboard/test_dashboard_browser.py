"""``risknet dashboard`` in a real headless Chromium: a live run over loopback Zenoh,
the same run from Parquet with the time slider, and what the page says when Zenoh
cannot be reached. Screenshots go to ``test-artifacts/`` (git-ignored)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from bridge.benchmarks.browser import Chromium, chromium_binary
from bridge.sim.network import net_shapes
from tests.bridge.dashboard.processes import DashboardProcess, free_port
from tests.helpers import read_table

pytestmark = [
    pytest.mark.sumo,
    pytest.mark.skipif(chromium_binary() is None, reason="needs chromium (apt-get install)"),
]

ROOT = Path(__file__).resolve().parents[3]
ARTIFACTS = ROOT / "test-artifacts"
RUN_ID = "dash-live"
STATUS = "document.getElementById('status').dataset"


@pytest.fixture(scope="module")
def browser():
    with Chromium(width=1280, height=800) as chromium:
        yield chromium


@pytest.fixture(scope="module")
def live(browser, tmp_path_factory):
    """The dashboard listening, the page open on it, then a run connecting and publishing;
    returns what the page showed and the run's dataset."""
    out = tmp_path_factory.mktemp("dash") / "data"
    zenoh_ep = f"tcp/127.0.0.1:{free_port()}"
    dash = DashboardProcess("--listen", zenoh_ep)
    try:
        browser.navigate(f"{dash.url}?run={RUN_ID}")
        # paced (1.5 s of wall time at least): the page subscribes to the run's tables
        # only once its websocket asks, and a headless run was over 0.7 s after connecting
        run = subprocess.run(
            [sys.executable, "-m", "bridge.cli", "run", "highway", "--duration", "6",
             "--out", out, "--run-id", RUN_ID, "--no-progress", "--connect", zenoh_ep,
             "--zenoh-budget", "1", "--alert", "field>5000:2500", "--realtime", "4"],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr
        # The run is over: its last published step is the page's for good.
        try:
            browser.wait_for(f"{STATUS}.run === '{RUN_ID}' && Number({STATUS}.step) > 0", 60)
            browser.wait_for("window.__risknet.state.network !== null", 30)
            alerts = browser.wait_for(
                "window.__risknet.state.alerts.length > 0 && window.__risknet.state.alerts", 30
            )
        except RuntimeError as exc:  # say what the page showed, and what the run printed
            page = browser.evaluate(
                "[document.getElementById('status').textContent, "
                "document.getElementById('message').textContent]"
            )
            raise AssertionError(f"{exc}; page: {page}; run: {run.stdout[-1500:]}") from None
        shown = browser.evaluate(f"Object.assign({{}}, {STATUS})")
        network = browser.evaluate("window.__risknet.state.network")
        browser.evaluate("initialView()")  # the picture: on the riskiest pair of this step
        browser.screenshot(ARTIFACTS / "dashboard-live.png")
        yield {"dash": dash, "out": out, "shown": shown, "network": network, "alerts": alerts}
    finally:
        if dash.proc.poll() is None:
            dash.stop()


def agents_at(out, step: int) -> int:
    agents = read_table(out, "agents")
    return agents.filter(pc.equal(agents.column("step"), step)).num_rows


def pairs_at(out, step: int) -> int:
    pairs = read_table(out, "pairs")
    return pairs.filter(pc.equal(pairs.column("step"), step)).num_rows


def check_png(data: bytes) -> None:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    import io

    import matplotlib.image

    pixels = matplotlib.image.imread(io.BytesIO(data), format="png")
    # the map has the road, the boxes and the lines: far more than a blank canvas
    assert len(np.unique(pixels.reshape(-1, pixels.shape[-1]), axis=0)) > 50


def test_live_page_shows_the_run_as_parquet_has_it(live, browser):
    shown, out = live["shown"], live["out"]
    step = int(shown["step"])
    assert shown["run"] == RUN_ID
    assert int(shown["agents"]) == agents_at(out, step) > 0
    assert int(shown["pairs"]) == pairs_at(out, step)
    # the road came from the run's `network` query: the net it loaded, shape for shape
    import sumo_scenarios

    net_file, _ = sumo_scenarios.build_network("highway", {})
    expected = net_shapes(net_file)
    assert [lane["shape"] for lane in live["network"]["lanes"]] == [
        lane["shape"] for lane in expected["lanes"]
    ]
    check_png((ARTIFACTS / "dashboard-live.png").read_bytes())


def test_live_alerts_are_listed_as_the_run_sent_them(live, browser):
    alerts = live["alerts"]
    assert {a["event"] for a in alerts} <= {"raised", "cleared"}
    raised = [a for a in alerts if a["event"] == "raised"]
    assert raised and all(a["rule"] == "field>5000:2500" and a["value"] >= 5000 for a in raised)
    pairs = read_table(live["out"], "pairs").to_pandas()
    first = raised[-1]  # the list is newest first
    row = pairs[(pairs.step == first["step"]) & (pairs.ego_id == first["ego_id"])
                & (pairs.other_id == first["other_id"])]  # fmt: skip
    assert row.field.iloc[0] == pytest.approx(first["value"], rel=1e-5)


def test_live_pair_plot_matches_parquet(live, browser):
    """Clicking the riskiest pair plots its measures; the values are the run's own."""
    browser.evaluate("document.querySelector('#pairs li').click()")
    series = browser.wait_for(
        "window.__risknet.state.series && window.__risknet.state.series.time.length > 0 "
        "&& window.__risknet.state.series",
        30,
    )
    pairs = read_table(live["out"], "pairs").to_pandas()
    mine = pairs[(pairs.ego_id == series["ego"]) & (pairs.other_id == series["other"])]
    by_time = dict(zip(mine.time.round(3), mine.field, strict=True))
    assert len(series["time"]) >= 5
    for t, value in zip(series["time"], series["series"]["field"], strict=True):
        assert value == pytest.approx(by_time[t], rel=1e-5)


def test_live_page_says_when_a_run_is_not_there(live, browser):
    browser.navigate(f"{live['dash'].url}?run=no-such-run")
    text = browser.wait_for(
        "document.getElementById('message').textContent.includes('not publishing here') "
        "&& document.getElementById('message').textContent",
        30,
    )
    assert "run no-such-run is not publishing here" in text


def test_data_mode_slider_shows_the_stored_steps(live, browser):
    out = live["out"]
    dash = DashboardProcess("--data", out, "--run", RUN_ID)
    try:
        browser.navigate(f"{dash.url}?step=20")
        browser.wait_for(f"{STATUS}.step === '20'", 30)
        assert int(browser.evaluate(f"{STATUS}.agents")) == agents_at(out, 20) > 0
        assert int(browser.evaluate(f"{STATUS}.pairs")) == pairs_at(out, 20)
        # the slider, as a person moves it
        browser.evaluate(
            "(() => { const s = document.getElementById('slider'); s.value = 45; "
            "s.dispatchEvent(new Event('input')); })()"
        )
        browser.wait_for(f"{STATUS}.step === '45'", 30)
        assert int(browser.evaluate(f"{STATUS}.agents")) == agents_at(out, 45)
        assert browser.evaluate("document.getElementById('timeline').hidden") is False
        # the pair plot of a stored run: the 30 s up to the slider's step, from Parquet
        browser.evaluate("document.querySelector('#pairs li').click()")
        series = browser.wait_for(
            "window.__risknet.state.series && window.__risknet.state.series.time.length > 0 "
            "&& window.__risknet.state.series",
            30,
        )
        pairs = read_table(out, "pairs").to_pandas()
        mine = pairs[(pairs.ego_id == series["ego"]) & (pairs.other_id == series["other"])]
        mine = mine[mine.step <= 45].sort_values("step")
        assert series["time"] == [round(t, 3) for t in mine.time]
        assert series["series"]["field"] == pytest.approx(mine.field.tolist(), rel=1e-5)
        check_png(browser.screenshot(ARTIFACTS / "dashboard-data.png"))
        check_zoom_and_follow(browser)
    finally:
        dash.stop()


def check_zoom_and_follow(browser):
    """Zoom, pan by dragging, click an agent to select it, follow it along the slider."""
    state = "window.__risknet.state"
    scale = browser.evaluate(f"{state}.view.scale")
    browser.evaluate("document.getElementById('zoom-in').click()")
    assert browser.evaluate(f"{state}.view.scale") == pytest.approx(1.5 * scale)
    before = browser.evaluate(f"[{state}.view.cx, {state}.view.cy]")
    browser.evaluate(  # a drag of 60 px right and 40 px down, in three moves
        "(() => { const c = document.getElementById('map'), r = c.getBoundingClientRect();"
        " const at = (dx, dy) => ({bubbles: true, clientX: r.left + 100 + dx,"
        " clientY: r.top + 100 + dy});"
        " c.dispatchEvent(new MouseEvent('mousedown', at(0, 0)));"
        " for (const [dx, dy] of [[20, 10], [40, 25], [60, 40]])"
        "   c.dispatchEvent(new MouseEvent('mousemove', at(dx, dy)));"
        " c.dispatchEvent(new MouseEvent('mouseup', at(60, 40))); })()"
    )
    after = browser.evaluate(f"[{state}.view.cx, {state}.view.cy, {state}.view.scale]")
    # the map follows the pointer: the centre moves the other way in x, y up is north
    assert after[0] == pytest.approx(before[0] - 60 / after[2])
    assert after[1] == pytest.approx(before[1] + 40 / after[2])
    agent = browser.evaluate(
        f"(() => {{ const f = {state}.frame, i = f.top[0].a, c = document.getElementById('map');"
        f" {state}.view.cx = f.agents.x[i]; {state}.view.cy = f.agents.y[i];"
        " const r = c.getBoundingClientRect(), o = {bubbles: true, clientX: r.left + r.width / 2,"
        " clientY: r.top + r.height / 2};"
        " c.dispatchEvent(new MouseEvent('mousedown', o));"
        " c.dispatchEvent(new MouseEvent('mouseup', o));"
        " return f.agents.id[i]; })()"
    )
    assert browser.evaluate(f"{state}.agent") == agent
    browser.evaluate("document.getElementById('follow').click()")
    browser.evaluate(
        "(() => { const s = document.getElementById('slider'); s.value = 50; "
        "s.dispatchEvent(new Event('input')); })()"
    )
    browser.wait_for(f"{STATUS}.step === '50'", 30)
    where = browser.evaluate(
        f"(() => {{ const f = {state}.frame, i = f.agents.id.indexOf({state}.agent);"
        f" return [f.agents.x[i], f.agents.y[i], {state}.view.cx, {state}.view.cy]; }})()"
    )
    assert where[2:] == pytest.approx(where[:2])


def test_unreachable_endpoint_is_said_in_the_page(browser):
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    dash = DashboardProcess("--connect", nowhere)
    try:
        browser.navigate(dash.url)
        text = browser.wait_for(
            "document.getElementById('message').textContent.includes('cannot reach') "
            "&& document.getElementById('message').textContent",
            30,
        )
        assert nowhere in text
    finally:
        dash.stop()
