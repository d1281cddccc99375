"""The dashboard in another process, for the dashboard's tests."""

from __future__ import annotations

import socket
import subprocess
import sys


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DashboardProcess:
    """``risknet dashboard ARGS --http 127.0.0.1:0`` in another process; its URL is read
    from the line it prints once the page can be loaded."""

    def __init__(self, *args) -> None:
        command = [sys.executable, "-m", "bridge.cli", "dashboard", *map(str, args)]
        command += ["--http", "127.0.0.1:0"]
        self.proc = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        line = self.proc.stdout.readline()
        if "http://" not in line:
            self.proc.kill()
            raise AssertionError(f"dashboard did not start: {line}{self.proc.stderr.read()}")
        self.url = line.split()[2]

    def stop(self) -> str:
        self.proc.terminate()
        _, err = self.proc.communicate(timeout=30)
        assert self.proc.returncode == 0, err
        return err
