"""Bad input to ``risknet serve``, ``risknet router`` and the control options: one line
on stderr, exit code 2, nothing started or written."""

from __future__ import annotations

import socket

import pytest
from helpers import risknet


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["serve", "--listen", "tcp/999.1.1.1:1"], "bad IPv4 address"),
        (["router", "--connect", "tcp/127.0.0.1:99999"], "bad port"),
        (["serve", "--zenoh-config", "/nonexistent.json5"], "no such file"),
        (["run", "highway", "--controller", "a/**/b/**/**"], "not a Zenoh key expression"),
        (["run", "highway", "--realtime", "-1"], "expected a number > 0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    proc = risknet(*args, "--out", tmp_path, check=False) if args[0] == "run" else None
    proc = proc or risknet(*args, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not (tmp_path / "runs.parquet").exists()


def test_a_taken_port_is_refused():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        proc = risknet("serve", "--listen", f"tcp/127.0.0.1:{s.getsockname()[1]}", check=False)
    assert proc.returncode == 2 and "cannot open a session" in proc.stderr
