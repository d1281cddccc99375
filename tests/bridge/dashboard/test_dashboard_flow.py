"""Flow control between the dashboard and a page: a page that does not acknowledge
gets one frame, the steps after it are dropped, and its next frame is the newest."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time

import aiohttp

from bridge.benchmarks.zenoh import synthetic_step
from bridge.live.bus import LiveBus
from bridge.live.sink import ZenohSink
from bridge.sim.session import StepState
from risknet.frame import PairScores
from tests.bridge.dashboard.processes import DashboardProcess, free_port


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


async def next_frame(ws) -> dict:
    while True:  # the run list comes between frames
        message = json.loads((await ws.receive(timeout=30)).data)
        if message["type"] == "frame":
            return message


async def page_figures(http, url: str) -> dict:
    async with http.get(url + "api/stats") as response:
        return (await response.json())["pages"][0]


async def slow_page(dash_url: str, sink: ZenohSink, base) -> tuple[dict, dict, dict, dict]:
    def write(step: int) -> None:
        frame = dataclasses.replace(base.frame, step=step, time=round(step * 0.1, 6))
        scores = PairScores(frame=frame, pairs=base.pairs, measures=base.measures)
        sink.write(StepState(frame, ()), scores)
        wait_for(lambda: not sink.queued_steps, 10, "the hand-off queue")

    async with aiohttp.ClientSession() as http:
        ws = await http.ws_connect(dash_url.replace("http://", "ws://") + "ws")
        await ws.send_json({"type": "watch", "run": "flow", "measure": "field", "top": 3})
        wait_for(lambda: sink.subscribed("pairs") and sink.subscribed("agents"), 20, "matching")
        write(1)
        first = await next_frame(ws)
        for step in range(2, 21):  # the page is busy: it acknowledges nothing
            write(step)
        deadline = time.monotonic() + 20
        while (held := await page_figures(http, dash_url))["received"] < 20:
            assert time.monotonic() < deadline, f"the dashboard received {held}"
            await asyncio.sleep(0.05)
        await ws.send_json({"type": "ack", "step": first["step"]})
        newest = await next_frame(ws)
        after = await page_figures(http, dash_url)
        await ws.close()
    return first, held, newest, after


def test_a_page_that_does_not_acknowledge_is_sent_the_newest_step_only():
    zenoh_ep = f"tcp/127.0.0.1:{free_port()}"
    dash = DashboardProcess("--listen", zenoh_ep)
    try:
        with LiveBus.open(connect=[zenoh_ep]) as bus:
            sink = ZenohSink(bus.session, "flow", alerts=[], budget=None)
            try:
                result = asyncio.run(slow_page(dash.url, sink, synthetic_step(300)))
            finally:
                sink.close("completed")
    finally:
        dash.stop()
    first, held, newest, after = result
    assert first["step"] == 1 and first["run"] == "flow" and len(first["top"]) == 3
    # 20 steps in, 1 frame out while the page was busy; then the newest, not step 2
    assert held["sent"] == 1 and held["dropped"] == 19
    assert newest["step"] == 20
    assert after["sent"] == 2 and after["dropped"] == 18
