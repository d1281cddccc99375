"""What ``risknet subscribe`` makes of the messages it gets: ones that are not what their
key says, a run restarted under the same id, options naming unknown measures, and a
run that starts after the subscriber."""

from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import sys
import time

import pyarrow as pa
import pytest
from helpers import risknet

from bridge.cli.subscribe import _json_line, _Watch
from bridge.live.codec import encode_ipc
from bridge.live.options import ARROW_STREAM
from bridge.live.subscriber import LiveMessage


def _msg(topic: str, payload: bytes, encoding: str = "application/json", run="r1"):
    return LiveMessage(
        key=f"risknet/{run}/{topic}", run_id=run, topic=topic, encoding=encoding,
        payload=payload, received_at=1.0,
    )  # fmt: skip


@pytest.mark.parametrize(
    "msg",
    [
        _msg("control", b"speed=20 please"),  # anyone may put commands there
        _msg("status", b"\xff\xfe not utf-8"),
        _msg("pairs", b"\x00\x01 not arrow", ARROW_STREAM),
    ],
    ids=["text", "bytes", "arrow"],
)
def test_a_message_that_is_not_what_its_key_says_is_counted_not_fatal(msg):
    # these ended `subscribe --json` (and the view) with a traceback
    watch = _Watch()
    watch.add(msg)
    assert watch.counts["undecodable"] == 1 and not watch.runs
    line = json.loads(_json_line(msg, None, "field"))
    assert line["undecodable_bytes"] == len(msg.payload) and line["encoding"] == msg.encoding
    assert msg.data() is None and msg.step is None


def test_good_messages_still_decode():
    table = pa.table({"step": pa.array([3], pa.int32()), "field": pa.array([2.5], pa.float32())})
    pairs = _msg("pairs", encode_ipc(table), ARROW_STREAM)
    status = _msg("status", json.dumps({"step": 3, "time": 0.3, "final": False}).encode())
    watch = _Watch()
    for msg in (pairs, status):
        watch.add(msg)
        assert not msg.undecodable
    assert watch.runs["r1"].pairs is pairs and watch.runs["r1"].status["step"] == 3
    assert json.loads(_json_line(pairs, None, "field"))["data"] == [{"step": 3, "field": 2.5}]


def test_a_run_restarted_under_the_same_id_is_running_again():
    # `--until-done` exited while the second run under the id was still publishing
    watch = _Watch()
    final = {"step": 100, "status": "completed", "final": True}
    watch.add(_msg("status", json.dumps(final).encode()))
    watch.add(_msg("alive", b'{"alive": false}'))
    assert watch.done(linger_s=-1.0)
    watch.add(_msg("alive", b'{"alive": true}'))  # the run again
    assert not watch.done(linger_s=-1.0) and not watch.runs["r1"].final
    watch.add(_msg("status", json.dumps(final).encode()))
    watch.add(_msg("status", json.dumps({"step": 1, "final": False}).encode()))
    assert not watch.done(linger_s=-1.0) and watch.runs["r1"].alive  # running, no alive seen


@pytest.mark.parametrize(
    "args, message",
    [
        (["--sort", "bogus"], "--sort: unknown measure 'bogus'"),
        (["--columns", "field,ttcc"], "--columns: unknown measure 'ttcc'"),
    ],
)
def test_unknown_measures_are_refused(args, message):
    # they left the rows unranked, or the column out of the view, without a word
    proc = risknet("subscribe", "--json", "--timeout", "1", *args, check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith(f"risknet: error: {message}"), proc.stderr


def _refuse(probe: socket.socket) -> float:
    """Accept one connection attempt and reset it (the port stays free); when it came."""
    conn, _ = probe.accept()
    came = time.monotonic()
    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    conn.close()
    return came


@pytest.mark.sumo
def test_a_subscriber_started_before_its_run_hears_a_short_run(tmp_path):
    # It retried its endpoint after 1, 2, 4, 4... s (Zenoh's default), and a run of
    # about a second fell between two tries: nothing received, exit 1.
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.listen()
        cli = [sys.executable, "-m", "bridge.cli"]
        sub = subprocess.Popen(
            [*cli, "subscribe", "risknet/**", "--connect", f"tcp/127.0.0.1:{port}", "--json",
             "--until-done", "--timeout", "60"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        # its tries reach this socket and are refused, as when no run is there: one as a
        # client, then as a peer at once and again after Zenoh's retry period (1 s by
        # default, a quarter second for the subscriber)
        probe.settimeout(60)
        _refuse(probe)
        first = _refuse(probe)
        second = _refuse(probe)
    assert second - first < 0.75
    # paced to the wall clock, so that what the subscriber can miss (its next try, a
    # quarter second after the last) is a fixed share of the run on any machine; headless,
    # the whole run lasted less than a second
    run = subprocess.run(
        [*cli, "run", "highway", "--duration", "4", "--realtime", "1", "--out",
         str(tmp_path / "d"), "--no-progress", "--listen", f"tcp/127.0.0.1:{port}"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    sent = int(re.search(r"sent .*status (\d+)", run.stdout).group(1))
    out, err = sub.communicate(timeout=120)
    assert sub.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    status = [line["data"] for line in lines if line["topic"] == "status"]
    assert "alive" in [line["topic"] for line in lines]
    # all but at most the first second of the run, and from the first one heard on, each
    # one the run sent, up to its final status
    assert len(status) >= sent - 1 and status[-1]["final"], (sent, status)
    steps = [s["step"] for s in status]
    assert steps == sorted(steps)
