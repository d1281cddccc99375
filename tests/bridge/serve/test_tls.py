"""The scoring service reachable only over TLS with access control (the example of
docs/zenoh.md), tested on loopback with certificates made here by openssl: the
allowed client (mutual TLS, its certificate's common name in the policy) is served,
a client with another valid certificate gets nothing, a plain TCP client cannot
even connect."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from risknet.client import ScoreClient, ScoreError

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certificates(folder: Path) -> None:
    """A CA, the service's certificate (localhost, 127.0.0.1) and two client ones."""
    key = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    openssl("req", "-x509", *key, "-days", "2", "-subj", "/CN=risknet-test-ca",
            "-keyout", "ca.key", "-out", "ca.pem", cwd=folder)  # fmt: skip
    (folder / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in ("service", "planner", "stranger"):
        openssl("req", *key, "-subj", f"/CN={name}",
                "-keyout", f"{name}.key", "-out", f"{name}.csr", cwd=folder)  # fmt: skip
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                "-CAcreateserial", "-days", "2", "-extfile", "san.cnf",
                "-out", f"{name}.pem", cwd=folder)  # fmt: skip


def service_config(folder: Path, endpoint: str) -> Path:
    config = {
        "mode": "peer",
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(folder / "ca.pem"),
            "listen_private_key": str(folder / "service.key"),
            "listen_certificate": str(folder / "service.pem"),
            "enable_mtls": True,
        }}},
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": [{
                "id": "score",
                "messages": ["query", "reply", "declare_queryable"],
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": ["risknet/score"],
            }],
            "subjects": [{"id": "planner", "cert_common_names": ["planner"]}],
            "policies": [{"rules": ["score"], "subjects": ["planner"]}],
        },
    }  # fmt: skip
    path = folder / "service.json5"
    path.write_text(json.dumps(config, indent=2))
    return path


def client_config(folder: Path, endpoint: str, name: str) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    tls = {
        "root_ca_certificate": str(folder / "ca.pem"),
        "connect_private_key": str(folder / f"{name}.key"),
        "connect_certificate": str(folder / f"{name}.pem"),
        "enable_mtls": True,
    }
    cfg.insert_json5("transport/link/tls", json.dumps(tls))
    return cfg


FRAME = {
    "agent_id": ["a", "b"], "kind": ["car", "car"], "x": [0.0, 20.0], "y": [0.0, 0.0],
    "vx": [30.0, 20.0], "vy": [0.0, 0.0], "heading": [0.0, 0.0], "length": [4.5, 4.5],
    "width": [1.8, 1.8],
}  # fmt: skip


def test_tls_and_access_control_let_only_the_named_client_score(tmp_path):
    make_certificates(tmp_path)
    port = free_port()
    config = service_config(tmp_path, f"tls/127.0.0.1:{port}")
    service = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "serve", "--zenoh-config", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert "answering risknet/score" in service.stdout.readline(), service.stderr.read()
        endpoint = f"tls/localhost:{port}"  # the name the certificate carries
        with ScoreClient(config=client_config(tmp_path, endpoint, "planner")) as planner:
            assert planner.score(FRAME, timeout=10).num_rows == 2
        with ScoreClient(config=client_config(tmp_path, endpoint, "stranger")) as stranger:
            with pytest.raises(ScoreError, match="no scoring service answered"):
                stranger.score(FRAME, timeout=2)
        with pytest.raises(ScoreError, match="cannot reach"):
            ScoreClient(f"tcp/127.0.0.1:{port}")  # no TLS: no session at all
    finally:
        service.terminate()
        service.wait(timeout=30)
