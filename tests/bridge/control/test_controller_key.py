"""``--controller`` names one controller: a key expression with wildcards is refused
before the run starts (several queryables would race for the first reply, and
``risknet/**`` would reach the run's own)."""

from __future__ import annotations

import socket

import pytest
from helpers import risknet


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("keyexpr", ["risknet/**", "ctl/*/acc", "acc$*"])
def test_a_controller_key_with_wildcards_is_refused_in_one_line(tmp_path, keyexpr):
    out = tmp_path / "out"
    proc = risknet("run", "highway", "--duration", "1", "--out", out, "--no-progress",
                   "--listen", f"tcp/127.0.0.1:{free_port()}", "--controller", keyexpr,
                   "--controller-timeout", "0.5", check=False)  # fmt: skip
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert f"--controller: {keyexpr!r} has a wildcard" in lines[0]
    assert not out.exists()  # refused before anything was written


def test_a_controller_key_that_is_no_key_expression_is_refused_in_one_line(tmp_path):
    proc = risknet("run", "highway", "--controller", "a//b", "--out", tmp_path, check=False)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "'a//b' is not a Zenoh key expression" in lines[0]


def test_the_library_refuses_a_wildcard_controller_too():
    # a caller of the hook, not the command line: no session is needed to refuse it
    from bridge.control.hooks import ControlHook

    with pytest.raises(ValueError, match="'risknet/\\*\\*' has a wildcard"):
        ControlHook(None, "r", controller="risknet/**")
