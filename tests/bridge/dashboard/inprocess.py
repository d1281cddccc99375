"""The live dashboard served in this process (a thread of its own), and a Zenoh peer that
publishes to it whatever a test wants, well-formed or not. In-process, a test can wait
on what the dashboard's watcher received (a condition it notifies), never on a timer."""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading

import aiohttp

from bridge.dashboard.live import LiveWatcher
from bridge.dashboard.server import Dashboard, serve
from bridge.live.bus import zenoh_config
from bridge.live.codec import encode_ipc
from tests.bridge.dashboard.processes import free_port

TIMEOUT_S = 30.0


class LiveServer:
    """``serve()`` on 127.0.0.1 (a free port) listening for Zenoh peers on ``endpoint``."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.dashboard = Dashboard()
        self.url = ""
        self.port = 0
        self.error: BaseException | None = None
        self._arrived = threading.Condition()
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()

        def open_watcher(notify):
            def notify_both() -> None:  # the server's wake-up, then the waiting test's
                notify()
                with self._arrived:
                    self._arrived.notify_all()

            return LiveWatcher(listen=[self.endpoint], notify=notify_both)

        def on_ready(host: str, port: int) -> None:
            self.port, self.url = port, f"http://{host}:{port}/"
            self._ready.set()

        try:
            await serve(
                self.dashboard, "127.0.0.1", 0, open_watcher=open_watcher, on_ready=on_ready,
                stop=self._stop,
            )  # fmt: skip
        except BaseException as exc:  # said by __enter__, in the test's thread
            self.error = exc
            self._ready.set()

    @property
    def watcher(self) -> LiveWatcher:
        return self.dashboard.watcher

    def wait_until(self, predicate, what: str) -> None:
        """Wait until ``predicate()`` holds, re-checked whenever the watcher got something."""
        with self._arrived:
            assert self._arrived.wait_for(predicate, TIMEOUT_S), f"timed out waiting for {what}"

    def wait_for_queryable(self, key: str) -> None:
        """Wait until the dashboard's session knows a queryable for ``key`` (a query sent
        before that would find no one to answer)."""
        querier = self.watcher.session.declare_querier(key)
        found = threading.Event()
        listener = querier.declare_matching_listener(
            lambda status: found.set() if status.matching else None
        )
        try:
            if querier.matching_status.matching:
                found.set()
            assert found.wait(TIMEOUT_S), f"no queryable for {key}"
        finally:
            listener.undeclare()
            querier.undeclare()

    def __enter__(self) -> LiveServer:
        self._thread.start()
        assert self._ready.wait(TIMEOUT_S), "the dashboard did not start"
        if self.error is not None:
            raise self.error
        return self

    def __exit__(self, *exc) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(TIMEOUT_S)


class Peer:
    """A Zenoh session connected to the dashboard; puts once a subscriber matches."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        self.session = zenoh.open(zenoh_config(connect=[endpoint]))
        self._publishers: dict[str, object] = {}
        self._listeners: list = []

    def publisher(self, key: str):
        """The publisher of ``key``, once the dashboard subscribes to it (Zenoh's matching
        status: a put before that would reach nobody)."""
        if key not in self._publishers:
            publisher = self.session.declare_publisher(key)
            matched = threading.Event()

            def on_matching(status) -> None:
                if status.matching:
                    matched.set()

            self._listeners.append(publisher.declare_matching_listener(on_matching))
            if publisher.matching_status.matching:
                matched.set()
            assert matched.wait(TIMEOUT_S), f"nobody subscribed to {key}"
            self._publishers[key] = publisher
        return self._publishers[key]

    def put(self, key: str, payload: bytes | str, attachment: dict | None = None) -> None:
        if isinstance(payload, str):
            payload = payload.encode()
        extra = {} if attachment is None else {"attachment": json.dumps(attachment).encode()}
        self.publisher(key).put(payload, **extra)

    def put_step(self, run_id: str, agents, pairs, columns: dict | None = None) -> None:
        """One step's agents and pairs tables, as a run's sink sends them (``columns``:
        the pairs table's ``risknet.columns`` metadata)."""
        step = int(agents.column("step")[0].as_py())
        time = float(agents.column("time")[0].as_py())
        meta = {} if columns is None else {"risknet.columns": json.dumps(columns)}
        attachment = {"step": step, "time": time}
        self.put(f"risknet/{run_id}/agents", encode_ipc(agents), attachment)
        self.put(f"risknet/{run_id}/pairs", encode_ipc(pairs, meta), attachment)

    def answer(self, key: str, payload: bytes) -> None:
        """Answer every query for ``key`` with ``payload`` (as a run answers its network)."""

        def on_query(query) -> None:
            with query:
                query.reply(key, payload)

        self._listeners.append(self.session.declare_queryable(key, on_query, complete=True))

    def close(self) -> None:
        try:
            for listener in self._listeners:
                with contextlib.suppress(Exception):  # one Zenoh has dropped already
                    listener.undeclare()
        finally:
            self.session.close()  # an open session would keep the interpreter from exiting

    def __enter__(self) -> Peer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def ws_url(server: LiveServer) -> str:
    return server.url.replace("http://", "ws://") + "ws"


async def in_thread(function, *args):
    """A blocking wait (Zenoh's matching, the watcher's condition) off the event loop."""
    return await asyncio.get_running_loop().run_in_executor(None, function, *args)


async def publish(server: LiveServer, peer: Peer, run_id: str, send) -> None:
    """A page watches ``run_id`` (the dashboard subscribes to its tables only then),
    ``send()`` puts a step's tables, and the dashboard has the step."""
    before = server.watcher.steps_received(run_id)
    async with aiohttp.ClientSession() as http, http.ws_connect(ws_url(server)) as ws:
        await ws.send_json({"type": "watch", "run": run_id})
        await in_thread(send)
        await in_thread(
            server.wait_until, lambda: server.watcher.steps_received(run_id) > before, run_id
        )
