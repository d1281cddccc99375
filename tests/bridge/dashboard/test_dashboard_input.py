"""The live dashboard against bad input: from Zenoh (anyone may publish under ``risknet/``),
from the HTTP API and the websocket (anyone may ask), and from other web sites (the
websocket's Origin). Each gets a clear answer, or is ignored, and no page or run is
left behind. The dashboard runs in this process; a Zenoh peer publishes to it."""

from __future__ import annotations

import asyncio
import json
import socket

import aiohttp
import pytest

from bridge.dashboard.live import LiveWatcher
from tests.bridge.dashboard.inprocess import (
    TIMEOUT_S,
    LiveServer,
    Peer,
    in_thread,
    publish,
    ws_url,
)
from tests.bridge.dashboard.processes import free_port
from tests.bridge.dashboard.test_dashboard_frames import agents_table, pairs_table

COLUMNS = {"field": {"unit": "N", "higher_is_riskier": True}}


@pytest.fixture(scope="module")
def live():
    """The dashboard and a peer, with one step of run ``r1`` held by the dashboard."""
    with LiveServer() as server, Peer(server.endpoint) as peer:
        asyncio.run(publish(server, peer, "r1", lambda: peer.put_step("r1", *step_tables())))
        yield server, peer


def step_tables():
    return agents_table(), pairs_table().replace_schema_metadata(
        {"risknet.columns": json.dumps(COLUMNS)}
    )


async def receive_until(ws, wanted: str) -> tuple[dict, list[dict]]:
    """The page's next ``wanted`` message and those before it; fails if the websocket
    ends first."""
    seen: list[dict] = []
    async with asyncio.timeout(TIMEOUT_S):
        while True:
            msg = await ws.receive()
            assert msg.type == aiohttp.WSMsgType.TEXT, (
                f"the websocket ended ({msg.type.name}, code {ws.close_code}) before a "
                f"{wanted} message; got {[m['type'] for m in seen]}"
            )
            message = json.loads(msg.data)
            if message["type"] == wanted:
                return message, seen
            seen.append(message)


async def get_json(server: LiveServer, route: str, **params) -> tuple[int, dict]:
    async with aiohttp.ClientSession() as http, http.get(server.url + route, params=params) as r:
        text = await r.text()
    try:
        return r.status, json.loads(text)
    except ValueError:  # aiohttp's own 500 page: the test says what came instead
        return r.status, {"not json": text}


# -- from Zenoh ---------------------------------------------------------------------------
def test_status_and_alerts_that_are_not_json_objects_are_ignored_and_counted(live):
    server, peer = live
    watcher = server.watcher
    ignored = dict(watcher.ignored)
    junk = ["null", '"x"', "{not json", "[1]"]  # a list last: the run list would read it
    for payload in junk:
        peer.put("risknet/junk/status", payload)
        peer.put("risknet/junk/alerts", payload)
    # NaN and infinity (Python's json writes them) are read as null. Sent last on the
    # same link (Zenoh keeps its order): once this run is known, the junk is in too.
    peer.put("risknet/after-junk/status", '{"status": "running", "step": 3, "time": NaN}')
    server.wait_until(lambda: watcher.knows("after-junk"), "the messages")
    status, info = asyncio.run(get_json(server, "api/info"))
    assert status == 200, info
    runs = {r["run_id"]: r for r in info["runs"]}
    assert "junk" not in runs  # a run is listed for its messages, and it sent none
    assert runs["after-junk"]["step"] == 3 and runs["after-junk"]["time"] is None
    _, stats = asyncio.run(get_json(server, "api/stats"))
    assert stats["ignored_messages"]["status"] == ignored.get("status", 0) + len(junk)
    assert stats["ignored_messages"]["alerts"] == ignored.get("alerts", 0) + len(junk)


def test_an_alert_with_nan_reaches_the_page_as_null(live):
    server, peer = live

    async def page() -> dict:
        async with aiohttp.ClientSession() as http, http.ws_connect(ws_url(server)) as ws:
            await ws.send_json({"type": "watch", "run": "nan-alert"})
            alert = '{"event": "raised", "rule": "ttc<1.5", "value": NaN, "time": Infinity}'
            await in_thread(peer.put, "risknet/nan-alert/alerts", alert)
            message, _ = await receive_until(ws, "alerts")
            return message

    assert asyncio.run(page())["alerts"] == [
        {"event": "raised", "rule": "ttc<1.5", "value": None, "time": None}
    ]


def test_a_page_whose_messages_cannot_be_sent_is_closed_and_forgotten(live, monkeypatch):
    """Whatever makes a page's messages fail, the page is told and closed, unlisted, and
    its run unsubscribed (the fault here: the watcher's alerts cannot be read)."""
    server, _ = live

    def broken(run_id, seq):
        raise RuntimeError("broken on purpose")

    monkeypatch.setattr(server.watcher, "alerts_since", broken)
    before = asyncio.run(get_json(server, "api/stats"))[1]

    async def page():
        async with aiohttp.ClientSession() as http, http.ws_connect(ws_url(server)) as ws:
            await ws.send_json({"type": "watch", "run": "victim"})
            async with asyncio.timeout(TIMEOUT_S):
                while (msg := await ws.receive()).type == aiohttp.WSMsgType.TEXT:
                    pass  # the run list, sent before the run is watched
            return msg, ws.close_code

    msg, code = asyncio.run(page())
    assert code == aiohttp.WSCloseCode.INTERNAL_ERROR and "reload" in msg.extra
    _, stats = asyncio.run(get_json(server, "api/stats"))
    assert [p for p in stats["pages"] if p["run"] == "victim"] == []
    assert [p["run"] for p in stats["closed"][len(before["closed"]) :]] == ["victim"]
    assert stats["send_errors"] == before["send_errors"] + 1
    # no subscriber to the run's tables is left: a run would publish them for nobody
    probe = server.watcher.session.declare_publisher("risknet/victim/pairs")
    try:
        assert not probe.matching_status.matching
    finally:
        probe.undeclare()


def test_a_step_that_cannot_be_read_is_a_502_with_one_line(live):
    server, peer = live

    def garbage() -> None:
        for table in ("agents", "pairs"):
            peer.put(f"risknet/garbage/{table}", b"not arrow", {"step": 1, "time": 0.1})

    asyncio.run(publish(server, peer, "garbage", garbage))
    status, body = asyncio.run(get_json(server, "api/frame", run="garbage"))
    assert status == 502 and body["error"].startswith("run 'garbage': its newest step cannot")
    assert "\n" not in body["error"]
    status, body = asyncio.run(get_json(server, "api/pair", run="garbage", ego="a", other="b"))
    assert status == 502 and "cannot be drawn" in body["error"]


def test_a_wildcard_run_id_subscribes_to_no_tables():
    watcher = LiveWatcher(listen=[f"tcp/127.0.0.1:{free_port()}"])
    probe = watcher.session.declare_publisher("risknet/some-run/pairs")
    try:
        for wildcard in ("*", "**", "$*", "some-run/*"):
            watcher.watch(wildcard)  # it would match (and make publish) every run's tables
            assert not probe.matching_status.matching, wildcard
            watcher.unwatch(wildcard)
        watcher.watch("some-run")  # the check itself: a run's own id does subscribe
        assert probe.matching_status.matching
    finally:
        probe.undeclare()
        watcher.close()


# -- from the HTTP API ----------------------------------------------------------------------
@pytest.mark.parametrize("run_id", ["", "a//b", "a/b", "*", "**", "$*", "a$b", "a#b", "a?b"])
def test_network_of_a_run_id_that_is_no_key_is_400(live, run_id):
    status, body = asyncio.run(get_json(live[0], "api/network", run=run_id))
    assert status == 400, body
    assert body["error"].startswith(f"bad run id {run_id!r}") and "\n" not in body["error"]


@pytest.mark.parametrize("reply", [b"not json", b"[1]"])
def test_network_answer_that_is_not_a_json_object_is_502(live, reply):
    server, peer = live
    run_id = f"odd-net-{len(reply)}"
    peer.answer(f"risknet/{run_id}/network", reply)
    server.wait_for_queryable(f"risknet/{run_id}/network")
    status, body = asyncio.run(get_json(server, "api/network", run=run_id))
    assert status == 502, body
    assert body["error"] == f"run {run_id} answered its network query with no JSON object"


def test_a_column_that_holds_no_numbers_is_refused_as_measure(live):
    server, _ = live
    status, body = asyncio.run(get_json(server, "api/frame", run="r1", measure="ego_id"))
    assert status == 400 and "'ego_id'" in body["error"] and "no numbers" in body["error"]
    status, frame = asyncio.run(get_json(server, "api/frame", run="r1", measure="field"))
    assert status == 200 and frame["step"] == 7 and frame["unit"] == "N"

    async def page() -> tuple[dict, dict]:
        async with aiohttp.ClientSession() as http, http.ws_connect(ws_url(server)) as ws:
            await ws.send_json({"type": "watch", "run": "r1", "measure": "ego_id"})
            error, _ = await receive_until(ws, "error")
            await ws.send_json({"type": "watch", "run": "r1", "measure": "ttc"})
            frame, _ = await receive_until(ws, "frame")  # the same page, still served
            return error, frame

    error, frame = asyncio.run(page())
    assert "'ego_id'" in error["error"] and frame["measure"] == "ttc"


# -- from the websocket -----------------------------------------------------------------
def test_a_websocket_message_that_is_not_an_object_is_ignored(live):
    server, _ = live

    async def page() -> dict:
        async with aiohttp.ClientSession() as http, http.ws_connect(ws_url(server)) as ws:
            for junk in ("[1]", '"x"', "null", "3", "{no json"):
                await ws.send_str(junk)
            await ws.send_json({"type": "watch", "run": "r1"})
            frame, _ = await receive_until(ws, "frame")
            return frame

    assert asyncio.run(page())["run"] == "r1"


def test_a_paused_page_is_sent_alerts_and_run_lists_but_no_frame(live):
    """What docs/dashboard.md says of Pause."""
    server, peer = live

    async def page() -> tuple[list[dict], dict]:
        async with aiohttp.ClientSession() as http, http.ws_connect(ws_url(server)) as ws:
            await ws.send_json({"type": "watch", "run": "r1", "paused": True})
            await in_thread(peer.put, "risknet/r1/alerts", '{"event": "raised", "rule": "p"}')
            _, before = await receive_until(ws, "alerts")
            _, between = await receive_until(ws, "runs")  # the run list keeps coming
            await ws.send_json({"type": "watch", "run": "r1", "paused": False})
            frame, _ = await receive_until(ws, "frame")
            return before + between, frame

    # r1's step was there all along: an unpaused page is sent it at once
    seen, frame = asyncio.run(page())
    assert "frame" not in [m["type"] for m in seen] and frame["step"] == 7


# -- from other web sites ---------------------------------------------------------------
def test_websocket_from_another_site_is_refused(live):
    server, _ = live
    own = f"127.0.0.1:{server.port}"
    local = f"localhost:{server.port}"
    rebound = f"evil.example:{server.port}"  # a site's name made to point at 127.0.0.1

    async def status(headers: dict) -> int:
        async with aiohttp.ClientSession() as http:
            try:
                async with http.ws_connect(ws_url(server), headers=headers) as ws:
                    await receive_until(ws, "runs")
                    return 101
            except aiohttp.WSServerHandshakeError as exc:
                return exc.status

    assert asyncio.run(status({"Origin": "http://evil.example"})) == 403
    assert asyncio.run(status({"Origin": "null"})) == 403  # a file:// page, a sandbox
    assert asyncio.run(status({"Origin": f"http://{rebound}", "Host": rebound})) == 403
    assert asyncio.run(status({"Origin": f"http://{own}"})) == 101  # the page itself
    assert asyncio.run(status({"Origin": f"http://{local}", "Host": local})) == 101
    assert asyncio.run(status({})) == 101  # not a browser: no Origin

    async def refusal() -> tuple[int, dict]:
        headers = {"Origin": "http://evil.example", "Connection": "Upgrade",
                   "Upgrade": "websocket", "Sec-WebSocket-Version": "13",
                   "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="}  # fmt: skip
        async with aiohttp.ClientSession() as http, http.get(ws_url(server).replace(
            "ws://", "http://"), headers=headers) as r:  # fmt: skip
            return r.status, await r.json()

    code, body = asyncio.run(refusal())
    assert code == 403 and body["error"].startswith("websocket refused: 'http://evil.example'")

    # the HTTP API too: a rebinding site's page is its own origin, but names itself
    async def api(host: str | None) -> int:
        headers = {} if host is None else {"Host": host}
        async with (
            aiohttp.ClientSession() as http,
            http.get(f"http://127.0.0.1:{server.port}/api/info", headers=headers) as r,
        ):
            return r.status

    assert asyncio.run(api(rebound)) == 403
    assert asyncio.run(api(local)) == 200 and asyncio.run(api(None)) == 200
    # a request that names no host at all (HTTP/1.0, a script) is not a browser's
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as raw:
        raw.sendall(b"GET /api/info HTTP/1.0\r\n\r\n")
        status_line = raw.makefile("rb").readline()
    assert status_line.split()[1] == b"200", status_line
