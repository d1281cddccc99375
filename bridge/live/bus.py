"""The Zenoh session a run or a subscriber opens: config, endpoints, and what was reached."""

from __future__ import annotations

import contextlib
import ipaddress
import json
import re
import socket
import time as wallclock
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from bridge.live.options import (
    LiveOptions,
    ZenohConfigError,
    ZenohUnavailable,
    default_endpoint,
)

if TYPE_CHECKING:
    import zenoh


def zenoh_config(
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    mode: str = "peer",
) -> zenoh.Config:
    """A Zenoh config: ``config_file`` (JSON5) if given, else a loopback peer.

    Without a file: peer mode, multicast scouting off, listening only on the
    ``listen`` endpoints and connecting to ``connect``. With a file the file
    decides everything (mode, scouting, TLS, access control) except the
    endpoints named here, which replace the file's.
    """
    import zenoh

    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ZenohConfigError(f"--zenoh-config {path}: no such file")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error types
            raise ZenohConfigError(f"--zenoh-config {path}: {one_line(exc)}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        return cfg
    try:
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except Exception as exc:
        raise ZenohConfigError(f"zenoh endpoints: {one_line(exc)}") from None
    return cfg


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    # zenoh appends Rust source locations ("at /root/.cargo/...rs:61."): noise for users.
    text = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", text)
    return text[:300]


_ENDPOINT = re.compile(r"^(?P<protocol>[a-z0-9+-]+)/(?P<address>[^#?]+)(?P<rest>[#?].*)?$")
# Protocols whose address is HOST:PORT (Zenoh's endpoint syntax: PROTOCOL/ADDRESS,
# optionally followed by ?config and #metadata); others (unixsock-stream, serial,
# vsock) are passed to Zenoh as they are.
_HOST_PORT_PROTOCOLS = {"tcp", "udp", "tls", "quic", "ws"}
_HOSTNAME = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*\.?$")


def _endpoint_problem(endpoint: str) -> str | None:
    """Why ``endpoint`` cannot be a valid Zenoh endpoint, or None."""
    match = _ENDPOINT.match(endpoint)
    if match is None:
        return "not PROTOCOL/ADDRESS"
    if match["protocol"] not in _HOST_PORT_PROTOCOLS:
        return None
    host, sep, port = match["address"].rpartition(":")
    if not sep or not host:
        return "no HOST:PORT"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        return f"bad port {port!r} (0-65535)"
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"bad IPv6 address {host!r}"
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return f"bad IPv4 address {host!r}"
    elif not _HOSTNAME.match(host):
        return f"bad host name {host!r}"
    return None


def check_endpoints(option: str, endpoints: Iterable[str]) -> None:
    for endpoint in endpoints:
        problem = _endpoint_problem(endpoint)
        if problem is not None:
            raise ZenohConfigError(
                f"{option} {endpoint!r}: {problem}; expected a Zenoh endpoint "
                "such as tcp/127.0.0.1:7448"
            )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _connected(session: zenoh.Session) -> bool:
    info = session.info
    return bool(list(info.routers_zid()) or list(info.peers_zid()))


@dataclass
class LiveBus:
    """An open Zenoh session for publishing, with what was asked and what happened."""

    session: zenoh.Session
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None
    notes: list[str] = field(default_factory=list)  # information lines (fallback port)
    warnings: list[str] = field(default_factory=list)  # e.g. unreachable --connect
    _closed: bool = False

    @classmethod
    def open(
        cls,
        *,
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
        config_file: str | Path | None = None,
        require: bool = False,
        connect_wait_s: float | None = None,
    ) -> LiveBus:
        """Open the run's session.

        Default (no endpoints, no file): listen on :func:`default_endpoint`,
        or on a free loopback port if that one is taken (noted). An explicit
        ``listen`` endpoint that cannot be bound is an error. An unreachable
        ``connect`` endpoint is a warning (Zenoh keeps retrying in the
        background) or, with ``require``, :class:`ZenohUnavailable`.
        """
        import zenoh

        check_endpoints("--connect", connect)
        check_endpoints("--listen", listen)
        connect, listen = list(connect), list(listen)
        notes: list[str] = []
        default_listen = not listen and not connect and config_file is None
        if default_listen:
            listen = [default_endpoint()]
        try:
            session = zenoh.open(
                zenoh_config(connect=connect, listen=listen, config_file=config_file)
            )
        except ZenohConfigError:
            raise
        except Exception as exc:
            if not default_listen:
                message = f"zenoh: cannot open a session ({one_line(exc)})"
                if listen:
                    raise ZenohConfigError(message) from None
                raise ZenohUnavailable(message) from None
            busy = listen[0]
            listen = [f"tcp/127.0.0.1:{_free_port()}"]
            try:
                session = zenoh.open(zenoh_config(listen=listen))
            except Exception as exc2:
                raise ZenohUnavailable(f"zenoh: cannot open a session ({one_line(exc2)})") from None
            notes.append(f"zenoh: {busy} is taken, listening on {listen[0]} instead")
        bus = cls(
            session=session,
            listen=listen,
            connect=connect,
            config_file=None if config_file is None else str(config_file),
            notes=notes,
        )
        if connect:
            if connect_wait_s is None:
                # a run that cannot go without the endpoint waits longer for a listener
                # slow to answer (a busy host) before it gives up
                connect_wait_s = REQUIRED_CONNECT_WAIT_S if require else CONNECT_WAIT_S
            deadline = wallclock.monotonic() + connect_wait_s
            while not _connected(session) and wallclock.monotonic() < deadline:
                wallclock.sleep(0.02)
            if not _connected(session):
                message = f"zenoh: cannot reach {', '.join(connect)}"
                if require:
                    bus.close()
                    raise ZenohUnavailable(f"{message} (--require-zenoh)")
                bus.warnings.append(
                    f"{message}; the run goes on and writes Parquet, Zenoh keeps retrying"
                )
        return bus

    def subscribe_hint(self) -> str:
        """The command that watches this bus from another terminal."""
        if self.listen:
            endpoint = self.listen[0]
            if endpoint == default_endpoint():
                return "risknet subscribe"
            return f"risknet subscribe --connect {endpoint}"
        if self.connect:
            return f"risknet subscribe --connect {self.connect[0]}"
        return "risknet subscribe --zenoh-config " + str(self.config_file)

    def where(self) -> str:
        parts = []
        if self.listen:
            parts.append("listening on " + ", ".join(self.listen))
        if self.connect:
            parts.append("connected to " + ", ".join(self.connect))
        if self.config_file:
            parts.append(f"config {self.config_file}")
        return "; ".join(parts) or "no endpoints"

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self.session.close()

    def __enter__(self) -> LiveBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: [s] how long a run waits for its --connect endpoints before it warns, and before it
#: gives up with --require-zenoh
CONNECT_WAIT_S = 1.0
REQUIRED_CONNECT_WAIT_S = 5.0


def open_bus(options: LiveOptions) -> LiveBus | None:
    if not options.enabled:
        return None
    return LiveBus.open(
        connect=options.connect,
        listen=options.listen,
        config_file=options.config_file,
        require=options.require,
    )
