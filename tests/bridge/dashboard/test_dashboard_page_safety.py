"""The page in a real headless Chromium shows what others wrote as text, never as HTML:
the measure comes from the URL (``?measure=``, echoed by the server) and the unit
from the pairs table's metadata, which anyone publishing on Zenoh writes. No SUMO: a
Zenoh peer publishes hand-built tables to a dashboard in this process."""

from __future__ import annotations

import asyncio
import json
import urllib.parse

import pytest

from bridge.benchmarks.browser import Chromium, chromium_binary
from tests.bridge.dashboard.inprocess import LiveServer, Peer, publish
from tests.bridge.dashboard.test_dashboard_frames import agents_table, pairs_table

pytestmark = pytest.mark.skipif(chromium_binary() is None, reason="needs chromium (apt-get)")

STATUS = "document.getElementById('status').dataset"
LEGEND = "document.getElementById('legend')"
UNIT = '<img src="nowhere.png" id="from-unit" onerror="window.pwned = 1">'
MEASURE = '<img src="nowhere.png" id="from-url" onerror="window.pwned = 1">'


@pytest.fixture(scope="module")
def page():
    """The dashboard holding a step of run ``xss`` whose unit is HTML, and a browser."""
    pairs = pairs_table().replace_schema_metadata(
        {"risknet.columns": json.dumps({"field": {"unit": UNIT, "higher_is_riskier": True}})}
    )
    with LiveServer() as server, Peer(server.endpoint) as peer, Chromium() as browser:
        asyncio.run(
            publish(server, peer, "xss", lambda: peer.put_step("xss", agents_table(), pairs))
        )
        yield server, browser


def open_run(server, browser, query: str = "") -> None:
    browser.navigate(f"{server.url}?run=xss{query}")
    # the frame came over the websocket: the page's own Origin is let in
    browser.wait_for(f"{STATUS}.run === 'xss' && {STATUS}.step === '7'", 30)


def test_a_unit_from_zenoh_is_shown_as_text(page):
    server, browser = page
    open_run(server, browser)
    shown = browser.evaluate(f"[{LEGEND}.querySelectorAll('img').length, {LEGEND}.textContent]")
    assert shown == [0, f"field [{UNIT}] · higher is riskier1,000 → 20,000 (log)"]


def test_a_measure_from_the_url_is_shown_as_text(page):
    server, browser = page
    open_run(server, browser, "&measure=" + urllib.parse.quote(MEASURE))
    shown = browser.evaluate(f"[{LEGEND}.querySelectorAll('img').length, {LEGEND}.textContent]")
    assert shown[0] == 0 and shown[1].startswith(f"{MEASURE} [] · higher is riskier")
    assert browser.evaluate("document.querySelectorAll('img').length") == 0


def test_a_measure_that_holds_no_numbers_is_said_in_the_page(page):
    server, browser = page
    browser.navigate(f"{server.url}?run=xss&measure=ego_id")
    text = browser.wait_for(
        "document.getElementById('message').textContent.includes('holds no numbers') "
        "&& document.getElementById('message').textContent",
        30,
    )
    assert text == "measure 'ego_id': that column of the pairs table holds no numbers"
