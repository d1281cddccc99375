"""``risknet dashboard`` refuses bad input with one line on stderr and exit code 2,
before it serves anything."""

from __future__ import annotations

import socket

import pytest

from bridge.cli import main
from bridge.store.runs import RunRecord, upsert_run


def refused(capsys, *args) -> str:
    assert main(["dashboard", *map(str, args)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("risknet: error: ")
    return err


@pytest.fixture
def dataset(tmp_path):
    """A dataset with two runs in runs.parquet and no agents stored."""
    for run_id in ("r-one", "r-two"):
        upsert_run(tmp_path, RunRecord(run_id, "highway", "{}", 1, "[]", 10.0, 0.1, "failed", ""))
    return tmp_path


def test_unknown_folder_run_or_empty_run_is_one_line(capsys, tmp_path, dataset):
    assert "no such folder" in refused(capsys, "--data", tmp_path / "nowhere")
    assert "not a risknet dataset" in refused(capsys, "--data", _empty(tmp_path))
    err = refused(capsys, "--data", dataset, "--run", "r-three")
    assert "--run r-three: not in" in err and "r-one" in err
    assert "holds 2 runs; choose one with --run" in refused(capsys, "--data", dataset)
    assert "no agents stored" in refused(capsys, "--data", dataset, "--run", "r-one")


def _empty(tmp_path):
    folder = tmp_path / "empty"
    folder.mkdir()
    return folder


@pytest.mark.parametrize("http", ["8050", "127.0.0.1:99999", "127.0.0.1:", "bad host:80"])
def test_bad_http_address(capsys, http):
    assert "--http" in refused(capsys, "--http", http)


def test_bad_endpoint_and_mixed_modes(capsys, dataset):
    assert "--connect 'tcp/999.1.1.1:1'" in refused(capsys, "--connect", "tcp/999.1.1.1:1")
    assert "takes no --connect" in refused(
        capsys, "--data", dataset, "--connect", "tcp/127.0.0.1:7448"
    )


def test_port_in_use(capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        err = refused(capsys, "--http", f"127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0")
    assert f"--http 127.0.0.1:{port}: cannot listen there" in err
