"""``risknet router`` with real processes: a campaign of 4 runs on 2 workers publishes
through it, and ``risknet subscribe --connect`` to the router sees every run's status."""

from __future__ import annotations

import json
import queue
import socket
import subprocess
import sys
import threading

import pytest
import zenoh
from helpers import risknet

pytestmark = pytest.mark.sumo  # real SUMO runs in their own processes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_until_subscribed(endpoint: str) -> None:
    """Returns once a subscription to risknet/** reaches the router (event: Zenoh's
    matching status of a probe publisher turns true)."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    matched = threading.Event()
    with zenoh.open(cfg) as probe:
        publisher = probe.declare_publisher("risknet/probe/status")
        listener = publisher.declare_matching_listener(lambda s: s.matching and matched.set())
        if publisher.matching_status.matching:
            matched.set()
        assert matched.wait(30), "risknet subscribe never subscribed through the router"
        listener.undeclare()


def test_a_campaign_through_the_router_is_watched_by_subscribe(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    (tmp_path / "c.toml").write_text(
        'name = "routed"\nduration = 1\nseeds = [1, 2, 3, 4]\n[[matrix]]\nscenario = "highway"\n'
    )
    router = start("router", "--listen", endpoint)
    watcher = None
    try:
        assert "risknet router: routing on" in router.stdout.readline(), router.stderr.read()
        watcher = start("subscribe", "risknet/**", "--connect", endpoint, "--json")
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [lines.put(x) for x in watcher.stdout], daemon=True).start()
        wait_until_subscribed(endpoint)  # else the first runs could end unseen
        campaign = risknet("campaign", tmp_path / "c.toml", "--workers", "2", "--out",
                           tmp_path / "data", "--connect", endpoint, "--no-progress")  # fmt: skip
        assert "4 to run on 2 workers" in campaign.stdout
        finals: dict[str, str] = {}
        while len(finals) < 4:
            message = json.loads(lines.get(timeout=60))
            if message["topic"] == "status" and message["data"].get("final"):
                finals[message["run_id"]] = message["data"]["status"]
        assert sorted(finals.values()) == ["completed"] * 4
        assert len({run_id.split("-")[1] for run_id in finals}) == 4  # the four seeds
    finally:
        for proc in (watcher, router):
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=30)
    assert router.returncode == 0
