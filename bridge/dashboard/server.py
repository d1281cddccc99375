"""The dashboard's web server (aiohttp): the page, its JSON API and the live websocket.

Routes (all JSON but the page and its files; docs/dashboard.md has the messages):

- ``GET /`` and ``/static/...``: the page, shipped in the package (no CDN);
- ``GET /api/info``: the mode, the runs (live: every run seen on Zenoh) and
  the state of the Zenoh connection, with a sentence for the page;
- ``GET /api/network?run=R``: the run's lane and junction shapes;
- ``GET /api/frame?run=R&step=K&measure=M&top=N``: one step (``--data``);
- ``GET /api/pair?run=R&ego=A&other=B[&step=K]``: one pair's measures over
  the last 30 s (of the live run, or up to step K of the stored one);
- ``GET /api/stats``: per page, the run's complete steps received, the frames
  sent and those dropped (for the benchmark);
- ``GET /ws``: live frames, pushed (refused to a page of another site: its Origin).

Flow control: a page acknowledges each frame once it has drawn it, and the
server sends the next one only then, always the newest step; the steps in
between are dropped (counted). So a slow or paused browser holds at most one
frame in flight; the Zenoh side never waits (``bridge.dashboard.live``).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import ipaddress
import json
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
from aiohttp import WSCloseCode, WSMsgType, web

from bridge.dashboard.frames import (
    BadMeasure,
    MeasureInfo,
    frame_message,
    measure_infos,
    pair_series,
)
from bridge.dashboard.live import BadRunId, LiveWatcher
from bridge.dashboard.stored import StoredRun
from bridge.live.bus import one_line
from bridge.live.codec import decode_ipc

STATIC_DIR = Path(__file__).with_name("static")
PAIR_WINDOW_S = 30.0  # [s] of simulated time in the pair plot
HISTORY_SPACING_S = 0.1  # [s] the pair plot's resolution (kept steps at least this apart)
MAX_TOP = 200
TICK_S = 0.5  # the run list and the connection state are refreshed this often
#: the close reason a page is given when its messages cannot be sent (at most 123 bytes)
SEND_FAILED = b"the dashboard could not send to this page; reload it"


def _dumps(message: dict) -> str:
    return json.dumps(message, separators=(",", ":"), allow_nan=False)


@dataclass
class _Latest:
    step: int
    time: float
    seq: int
    agents: pa.Table
    pairs: pa.Table
    measures: dict[str, MeasureInfo]


class LiveHub:
    """Decodes the complete steps of the runs that pages watch, keeps 30 s of each
    watched run's pairs for the pair plot, and composes frames (cached per step)."""

    def __init__(self, watcher: LiveWatcher) -> None:
        self.watcher = watcher
        self._seq: dict[str, int] = {}
        self.latest: dict[str, _Latest] = {}
        self.history: dict[str, collections.deque] = {}
        self._frames: dict[tuple, str] = {}

    def take(self, run_id: str) -> _Latest | None:
        """Decode what arrived for ``run_id`` since the last call; the newest step."""
        items = self.watcher.complete_since(run_id, self._seq.get(run_id, 0))
        if not items:
            return self.latest.get(run_id)
        history = self.history.setdefault(run_id, collections.deque())
        for item in items:  # the pair plot's history: a step per HISTORY_SPACING_S
            if not history or item.time - history[-1][0] >= HISTORY_SPACING_S - 1e-9:
                history.append((item.time, decode_ipc(item.pairs)))
        last = items[-1]
        while history and history[0][0] < last.time - PAIR_WINDOW_S:
            history.popleft()
        self._seq[run_id] = last.seq
        pairs = history[-1][1] if history[-1][0] == last.time else decode_ipc(last.pairs)
        self.latest[run_id] = _Latest(
            last.step, last.time, last.seq, decode_ipc(last.agents), pairs,
            measure_infos(pairs.schema),
        )  # fmt: skip
        return self.latest[run_id]

    def frame_text(self, run_id: str, measure: str, top: int) -> tuple[_Latest, str] | None:
        latest = self.take(run_id)
        if latest is None:
            return None
        cache_key = (run_id, latest.step, measure, top)
        text = self._frames.get(cache_key)
        if text is None:
            if len(self._frames) > 64:
                self._frames.clear()
            message = frame_message(
                run_id, latest.agents, latest.pairs, measure, top, latest.measures
            )
            text = self._frames[cache_key] = _dumps(message)
        return latest, text

    def pair(self, run_id: str, ego: str, other: str) -> dict:
        self.take(run_id)
        tables = [t for _, t in self.history.get(run_id, ())]
        latest = self.latest.get(run_id)
        columns = sorted(latest.measures) if latest else []
        return pair_series(tables, ego, other, columns)


@dataclass
class _Page:
    """One open page on the websocket."""

    ws: web.WebSocketResponse
    run: str | None = None
    measure: str = "field"
    top: int = 10
    paused: bool = False
    in_flight: bool = False
    sent_step: int | None = None
    sent_seq: int = 0
    sent: int = 0
    alert_seq: int = 0
    runs_due: bool = False  # the run list is to be sent again
    error: str | None = None  # the last error sent to the page (each is sent once)
    gone: bool = False  # forgotten by the server: nothing more is watched for it
    wake: asyncio.Event = field(default_factory=asyncio.Event)


class Dashboard:
    """The web application over a live :class:`LiveWatcher` or a :class:`StoredRun`."""

    def __init__(self, stored: StoredRun | None = None) -> None:
        # live mode: the watcher is attached once the HTTP port is bound (serve)
        self.stored = stored
        self.watcher: LiveWatcher | None = None
        self.hub: LiveHub | None = None
        self.pages: list[_Page] = []
        self._networks: dict[str, dict] = {}
        self._finished: list[dict] = []  # figures of pages that closed
        self.bad_steps = 0  # steps that could not be composed into a frame
        self.send_errors = 0  # pages ended because a message could not be sent to them
        self.http_host: str | None = None  # the host served (serve); None: loopback
        self._closing: set[asyncio.Task] = set()  # websockets being closed by the server
        self.app = web.Application(middlewares=[self._served_host])
        self.app.add_routes(
            [
                web.get("/", self._index),
                web.static("/static", STATIC_DIR, show_index=False),
                web.get("/api/info", self._info),
                web.get("/api/network", self._network),
                web.get("/api/frame", self._frame),
                web.get("/api/pair", self._pair),
                web.get("/api/stats", self._stats),
                web.get("/ws", self._websocket),
            ]
        )

    def attach(self, watcher: LiveWatcher) -> None:
        self.watcher, self.hub = watcher, LiveHub(watcher)

    # -- plain requests -------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html")

    async def _info(self, request: web.Request) -> web.Response:
        return web.json_response(self.info(), dumps=_dumps)

    def info(self) -> dict:
        if self.stored is not None:
            return {"mode": "data", "runs": [self.stored.info()], "connection": None}
        if self.watcher is None:
            return {"mode": "live", "runs": [], "connection": None}
        return {
            "mode": "live",
            "runs": self.watcher.runs(),
            "connection": self.watcher.connection(),
        }

    async def _network(self, request: web.Request) -> web.Response:
        run_id = request.query.get("run", "")
        shapes = self._networks.get(run_id)
        if shapes is None:
            loop = asyncio.get_running_loop()
            try:
                if self.stored is not None:
                    if run_id != self.stored.run_id:
                        return _error(404, f"unknown run {run_id!r}")
                    shapes = await loop.run_in_executor(None, self.stored.network)
                elif self.watcher is None:
                    return _error(503, "starting")
                else:
                    shapes = await loop.run_in_executor(None, self.watcher.network, run_id)
            except BadRunId as exc:
                return _error(400, str(exc))
            except LookupError as exc:
                return _error(404, str(exc))
            except ValueError as exc:  # the run's answer was not a JSON object
                return _error(502, one_line(exc))
            self._networks[run_id] = shapes
        return web.json_response(shapes, dumps=_dumps)

    async def _frame(self, request: web.Request) -> web.Response:
        query = request.query
        measure, top = query.get("measure", "field"), _top(query.get("top"))
        if self.stored is None:
            if self.hub is None:
                return _error(503, "starting")
            try:
                found = self.hub.frame_text(query.get("run", ""), measure, top)
            except BadMeasure as exc:
                return _error(400, str(exc))
            except Exception as exc:  # what a run published cannot be drawn: its fault
                self.bad_steps += 1
                return _error(502, f"run {query.get('run')!r}: {_cannot_draw(exc)}")
            if found is None:
                return _error(404, f"no step of run {query.get('run')!r} has arrived")
            return web.Response(text=found[1], content_type="application/json")
        stored = self.stored
        if query.get("run", stored.run_id) != stored.run_id:
            return _error(404, f"unknown run {query.get('run')!r}")
        try:
            step = int(query.get("step", stored.first_step))
        except ValueError:
            return _error(400, f"bad step {query.get('step')!r}")
        step = min(max(step, stored.first_step), stored.last_step)
        loop = asyncio.get_running_loop()
        try:
            message = await loop.run_in_executor(None, self._stored_frame, step, measure, top)
        except BadMeasure as exc:
            return _error(400, str(exc))
        return web.Response(text=_dumps(message), content_type="application/json")

    def _stored_frame(self, step: int, measure: str, top: int) -> dict:
        agents = self.stored.table_at("agents", step)
        pairs = self.stored.table_at("pairs", step)
        message = frame_message(self.stored.run_id, agents, pairs, measure, top)
        if message["step"] is None:  # a step without agents
            message["step"], message["time"] = step, step * self.stored.step_length
        return message

    async def _pair(self, request: web.Request) -> web.Response:
        query = request.query
        ego, other = query.get("ego", ""), query.get("other", "")
        loop = asyncio.get_running_loop()
        if self.stored is None:
            if self.hub is None:
                return _error(503, "starting")
            try:
                message = self.hub.pair(query.get("run", ""), ego, other)
            except Exception as exc:  # as in _frame: the run's tables cannot be read
                return _error(502, f"run {query.get('run')!r}: {_cannot_draw(exc)}")
        else:
            try:
                step = int(query.get("step", self.stored.last_step))
            except ValueError:
                return _error(400, f"bad step {query.get('step')!r}")
            message = await loop.run_in_executor(None, self._stored_pair, ego, other, step)
        return web.Response(text=_dumps(message), content_type="application/json")

    def _stored_pair(self, ego: str, other: str, step: int) -> dict:
        tables = self.stored.pair_tables(ego, other, step, PAIR_WINDOW_S)
        columns = sorted(measure_infos(tables[0].schema)) if tables else []
        return pair_series(tables, ego, other, columns)

    def _page_figures(self, page: _Page) -> dict:
        """Frames sent to a page, and the run's complete steps it was not sent (dropped)."""
        received = self.watcher.steps_received(page.run) if self.watcher and page.run else 0
        return {"run": page.run, "received": received, "sent": page.sent,
                "dropped": max(0, received - page.sent)}  # fmt: skip

    async def _stats(self, request: web.Request) -> web.Response:
        pages = [self._page_figures(p) for p in self.pages]
        stats = {
            "pages": pages,
            "closed": self._finished,
            "bad_steps": self.bad_steps,
            "send_errors": self.send_errors,
            "ignored_messages": dict(self.watcher.ignored) if self.watcher else {},
        }
        return web.json_response(stats, dumps=_dumps)

    # -- the live websocket ------------------------------------------------------------
    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if origin is not None and not self._own_origin(origin, request.host):
            # A browser sends the Origin of the page that opens the websocket, and no
            # same-origin rule guards websockets: any site the user visits could else
            # read the live frames from this machine.
            return _error(403, f"websocket refused: {origin[:100]!r} is not this dashboard")
        # timeout: how long close() waits for a page's answer (a stopped browser gives none)
        ws = web.WebSocketResponse(max_msg_size=1 << 20, timeout=2.0)
        await ws.prepare(request)
        page = _Page(ws)
        self.pages.append(page)
        sender = asyncio.create_task(self._send_loop(page))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._on_page_message(page, msg.data)
        finally:
            sender.cancel()
            # Forgotten before anything else is awaited: whatever ended the page (its
            # sender failing, this handler cancelled), it is unlisted and unsubscribed.
            self._forget(page)
            with contextlib.suppress(asyncio.CancelledError):
                await sender
        return ws

    def _own_origin(self, origin: str, host: str) -> bool:
        """Whether ``origin`` is a page of this dashboard: the address the browser asked
        for (the Host header) and a name this dashboard is served under (the host of
        ``--http``; on loopback, any loopback name: ``localhost``, an SSH tunnel; on
        0.0.0.0 or ::, any). The name check refuses a site whose name was made to point
        at 127.0.0.1 (DNS rebinding: its Origin and Host agree)."""
        parts = urllib.parse.urlsplit(origin)
        if parts.scheme not in ("http", "https") or parts.netloc.lower() != host.lower():
            return False
        return self._serves_name(parts.hostname or "")

    def _serves_name(self, name: str) -> bool:
        """Whether the dashboard is served under host ``name`` (see _own_origin)."""
        served = (self.http_host or "127.0.0.1").lower()
        if served in ("", "0.0.0.0", "::"):
            return True
        name = name.lower()
        return name == served or (_is_loopback(served) and _is_loopback(name))

    @web.middleware
    async def _served_host(self, request: web.Request, handler):
        # DNS rebinding: a site whose name was made to point at 127.0.0.1 is the same
        # origin as itself, so a page of it may read /api/* like the dashboard's own;
        # its requests carry its name in Host, which this dashboard is not served under
        host = request.headers.get("Host")  # none: not a browser (HTTP/1.0, a script)
        if host is not None and not self._serves_name(
            urllib.parse.urlsplit(f"//{host}").hostname or ""
        ):
            served = self.http_host or "127.0.0.1"
            return _error(
                403,
                f"host {host[:100]!r}: this dashboard is served as {served!r}; open it under "
                "that name, or serve it under the name you use (--http NAME:PORT)",
            )
        return await handler(request)

    def _forget(self, page: _Page) -> None:
        """Unlist the page and unwatch its run, once (its sender and its handler both
        come here)."""
        if page.gone:
            return
        page.gone = True
        self.pages.remove(page)
        self._finished.append(self._page_figures(page))
        self._watch(page, None)

    def _on_page_message(self, page: _Page, text: str) -> None:
        if page.gone:  # its websocket is closing: a late "watch" would subscribe again
            return
        try:
            message = json.loads(text)
        except ValueError:
            return
        if not isinstance(message, dict):  # [1], "x", null: no message of the page's
            return
        kind = message.get("type")
        if kind == "ack":
            page.in_flight = False
        elif kind == "watch":
            run = str(message.get("run") or "") or None
            if run != page.run:
                page.sent_step, page.sent_seq, page.alert_seq, page.sent = None, 0, 0, 0
                self._watch(page, run)
            page.measure = str(message.get("measure") or "field")
            page.top = _top(message.get("top"))
            page.paused = bool(message.get("paused"))
            page.in_flight, page.error = False, None
        page.wake.set()

    async def close_pages(self) -> None:
        """Close every page's websocket (the server stops: pages stop waiting)."""
        for page in list(self.pages):
            with contextlib.suppress(Exception):
                await page.ws.close(code=WSCloseCode.GOING_AWAY, message=b"dashboard stopped")

    def _watch(self, page: _Page, run: str | None) -> None:
        if self.watcher is not None:
            if page.run is not None:
                self.watcher.unwatch(page.run)
            if run is not None:
                self.watcher.watch(run)
        page.run = run

    def wake_all(self) -> None:
        for page in self.pages:
            page.wake.set()

    async def _send_loop(self, page: _Page) -> None:
        try:
            await self._send_messages(page)
        except Exception:
            # A send that failed (the page went away mid-send) or a message that could
            # not be made: this page ends. It is forgotten now, then closed in a task of
            # its own (the handler cancels this one once the close ends its receive loop).
            self.send_errors += 1
            self._forget(page)
            task = asyncio.create_task(_close_quietly(page.ws, SEND_FAILED))
            self._closing.add(task)
            task.add_done_callback(self._closing.discard)

    async def _send_messages(self, page: _Page) -> None:
        # Every send to a page happens here, so a browser that reads nothing blocks
        # its own loop and no other page's.
        await page.ws.send_str(_dumps({"type": "runs", **self.info()}))
        while not page.ws.closed:
            await page.wake.wait()
            page.wake.clear()
            if page.runs_due:
                page.runs_due = False
                await page.ws.send_str(_dumps({"type": "runs", **self.info()}))
            if page.run is None or self.hub is None:
                continue
            alerts, page.alert_seq = self.watcher.alerts_since(page.run, page.alert_seq)
            if alerts:
                await page.ws.send_str(_dumps({"type": "alerts", "alerts": alerts[-50:]}))
            if page.in_flight or page.paused:
                continue
            try:
                found = self.hub.frame_text(page.run, page.measure, page.top)
            except BadMeasure as exc:  # the page asked for it: say so, once per setting
                if page.error != str(exc):
                    page.error = str(exc)
                    await page.ws.send_str(_dumps({"type": "error", "error": page.error}))
                continue
            except Exception:  # a step that cannot be drawn: skip it, not the page
                self.bad_steps += 1
                continue
            if found is None or found[0].step == page.sent_step:
                continue
            latest, text = found
            page.in_flight, page.sent_step, page.sent_seq = True, latest.step, latest.seq
            page.sent += 1
            await page.ws.send_str(text)

    async def tick(self, stop: asyncio.Event) -> None:
        """Have the run list and the connection state sent to every page, every TICK_S."""
        while not stop.is_set():
            for page in self.pages:
                page.runs_due = True
            self.wake_all()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), TICK_S)


def _top(text) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        return 10
    return min(max(value, 0), MAX_TOP)


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"error": message}, status=status)


def _cannot_draw(exc: Exception) -> str:
    return f"its newest step cannot be drawn ({type(exc).__name__}: {one_line(exc)[:200]})"


def _is_loopback(name: str) -> bool:
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


async def _close_quietly(ws: web.WebSocketResponse, reason: bytes) -> None:
    # The page may be gone already (that may be why a send failed): close() then fails
    # too, and there is nobody left to tell.
    with contextlib.suppress(Exception):
        await ws.close(code=WSCloseCode.INTERNAL_ERROR, message=reason)


class PortInUse(OSError):
    """The HTTP address cannot be bound."""


async def serve(
    dashboard: Dashboard,
    host: str,
    port: int,
    *,
    open_watcher=None,
    on_ready=None,
    stop: asyncio.Event | None = None,
) -> None:
    """Bind ``host:port`` (:class:`PortInUse` if that fails) before anything else, then
    attach ``open_watcher(notify)`` (live mode) and serve until ``stop`` is set.
    ``on_ready(host, port)`` is called once the page can be loaded."""
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    runner = web.AppRunner(
        dashboard.app, access_log=None, handle_signals=False, shutdown_timeout=2.0
    )
    await runner.setup()
    dashboard.http_host = host  # the pages' own origin (the websocket's Origin check)
    try:
        await web.TCPSite(runner, host, port).start()
    except OSError as exc:
        await runner.cleanup()
        raise PortInUse(f"--http {host}:{port}: cannot listen there ({exc.strerror})") from None

    def notify() -> None:  # from Zenoh's threads: hand over to the loop and return
        with contextlib.suppress(RuntimeError):  # the loop has closed
            loop.call_soon_threadsafe(dashboard.wake_all)

    ticker = None
    try:
        if open_watcher is not None:
            dashboard.attach(await loop.run_in_executor(None, open_watcher, notify))
        if on_ready is not None:
            on_ready(host, runner.addresses[0][1])
        ticker = asyncio.create_task(dashboard.tick(stop))
        await stop.wait()
    finally:
        if ticker is not None:
            ticker.cancel()
        await dashboard.close_pages()
        await runner.cleanup()
        if dashboard.watcher is not None:
            dashboard.watcher.close()
