"""Headless Chromium driven over the DevTools protocol, for the dashboard's tests and
benchmark.

Chromium (Debian's ``chromium`` package) starts with ``--remote-debugging-port=0``
and prints the websocket it listens on (loopback); this module reads that line,
so nothing waits on a timer to find the browser. Commands go over that
websocket (aiohttp's client, on an event loop in a thread of its own, so the
callers stay synchronous). Waiting for the page happens in the page:
:meth:`Chromium.wait_for` evaluates a promise that resolves when a condition
holds, checked whenever the DOM changes and at every animation frame.
:meth:`pause` stops the whole browser (SIGSTOP to its process group), the
hardest case of a slow browser.
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import threading
from pathlib import Path

_LISTENING = re.compile(r"DevTools listening on (ws://\S+)")

_WAIT_JS = """
new Promise((resolve, reject) => {
  const check = () => { try { const v = (%s); if (v) { done(); resolve(v); } } catch (e) {} };
  const observer = new MutationObserver(check);
  let frame = 0;
  const tick = () => { check(); frame = requestAnimationFrame(tick); };
  const timer = setTimeout(() => { done(); reject(new Error("timed out: " + %s)); }, %d);
  const poll = setInterval(check, 50);  // a page that is not painted runs no animation frames
  function done() { observer.disconnect(); cancelAnimationFrame(frame); clearTimeout(timer);
                    clearInterval(poll); }
  observer.observe(document, {subtree: true, attributes: true, childList: true});
  tick();
})
"""


class BrowserUnavailable(RuntimeError):
    """No Chromium on this machine (Debian: apt-get install chromium)."""


def chromium_binary() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class Chromium:
    """One headless browser with one page; ``close()`` is safe to call twice."""

    def __init__(self, width: int = 1280, height: int = 800, start_timeout_s: float = 60.0):
        binary = chromium_binary()
        if binary is None:
            raise BrowserUnavailable("no chromium on PATH (Debian: apt-get install chromium)")
        self.profile = tempfile.mkdtemp(prefix="risknet-chromium-")
        command = [
            binary, "--headless=new", "--disable-gpu", "--no-first-run",
            "--no-default-browser-check", "--disable-extensions", "--mute-audio",
            "--disable-background-networking", "--disable-component-update",
            "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
            "--disable-backgrounding-occluded-windows", f"--window-size={width},{height}",
            "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0",
            f"--user-data-dir={self.profile}", "about:blank",
        ]  # fmt: skip
        if os.geteuid() == 0:
            command.insert(1, "--no-sandbox")  # Chromium refuses to run its sandbox as root
        self.proc = subprocess.Popen(
            command,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # its own process group: pause() stops all of it
        )
        self._found = threading.Event()
        self._browser_ws: str | None = None
        self.log: list[str] = []
        threading.Thread(target=self._read_stderr, daemon=True).start()
        self._closed = False
        if not self._found.wait(start_timeout_s) or self._browser_ws is None:
            self.close()
            raise BrowserUnavailable("chromium did not start: " + " ".join(self.log[-5:]))
        self._ids = itertools.count(1)
        self._loop = asyncio.new_event_loop()
        threading.Thread(target=self._loop.run_forever, daemon=True).start()
        self._call(self._connect())

    def _read_stderr(self) -> None:
        # Also keeps the pipe drained: a full pipe would stall Chromium.
        for line in self.proc.stderr:
            if not self._found.is_set():
                match = _LISTENING.search(line)
                if match:
                    self._browser_ws = match.group(1)
                    self._found.set()
                    continue
            self.log.append(line.rstrip())
            del self.log[:-200]
        self._found.set()  # the browser ended

    def _call(self, coroutine, timeout: float | None = None):
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result(timeout)

    async def _connect(self) -> None:
        import aiohttp

        port = self._browser_ws.split("//", 1)[1].split("/", 1)[0]
        self._http = aiohttp.ClientSession()
        async with self._http.get(f"http://{port}/json/list") as response:
            targets = await response.json(content_type=None)
        page = next(t for t in targets if t.get("type") == "page")
        self._ws = await self._http.ws_connect(page["webSocketDebuggerUrl"], max_msg_size=0)
        self._waiting: dict[int, asyncio.Future] = {}
        self._reader = asyncio.create_task(self._read())

    async def _read(self) -> None:
        async for msg in self._ws:
            message = json.loads(msg.data)
            future = self._waiting.pop(message.get("id"), None)
            if future is not None and not future.done():
                future.set_result(message)

    async def _send(self, method: str, params: dict) -> dict:
        ident = next(self._ids)
        future = asyncio.get_running_loop().create_future()
        self._waiting[ident] = future
        await self._ws.send_str(json.dumps({"id": ident, "method": method, "params": params}))
        return await future

    def command(self, method: str, timeout: float = 60.0, **params) -> dict:
        """One DevTools command; its ``result`` (RuntimeError on a protocol error)."""
        reply = self._call(self._send(method, params), timeout)
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def evaluate(self, expression: str, timeout: float = 60.0):
        """The value of a JavaScript expression in the page (promises are awaited)."""
        result = self.command(
            "Runtime.evaluate",
            timeout=timeout + 5,
            expression=expression,
            awaitPromise=True,
            returnByValue=True,
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            raise RuntimeError(f"in the page: {text}")
        return result.get("result", {}).get("value")

    def navigate(self, url: str, timeout: float = 60.0) -> None:
        self.command("Page.navigate", url=url)
        self.wait_for("document.readyState === 'complete'", timeout)

    def wait_for(self, condition: str, timeout: float = 60.0):
        """Wait, in the page, until the JavaScript ``condition`` is truthy; its value."""
        script = _WAIT_JS % (condition, json.dumps(condition), int(timeout * 1000))
        return self.evaluate(script, timeout)

    def screenshot(self, path: str | Path) -> bytes:
        data = base64.b64decode(self.command("Page.captureScreenshot", format="png")["data"])
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(data)
        return data

    def pause(self) -> None:
        """Stop every process of the browser (it reads nothing until :meth:`resume`)."""
        os.killpg(self.proc.pid, signal.SIGSTOP)

    def resume(self) -> None:
        os.killpg(self.proc.pid, signal.SIGCONT)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        loop = getattr(self, "_loop", None)
        if loop is not None:
            if getattr(self, "_http", None) is not None:
                try:
                    self._call(self._http.close(), timeout=5)
                except Exception:
                    pass
            loop.call_soon_threadsafe(loop.stop)
        try:
            os.killpg(self.proc.pid, signal.SIGCONT)
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
