"""``risknet dashboard``: the live risk map in a browser, or a stored run with a slider."""

from __future__ import annotations

import argparse
import ipaddress
import signal
import sys
import urllib.parse

from bridge.cli.common import UserError
from bridge.cli.live_args import add_watch_options

DEFAULT_HTTP = "127.0.0.1:8050"


def add_dashboard_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--http",
        default=DEFAULT_HTTP,
        metavar="HOST:PORT",
        help=f"where the page is served (default {DEFAULT_HTTP}, this machine only; "
        "port 0: a free one)",
    )
    add_watch_options(p)
    p.add_argument(
        "--data", metavar="DIR", help="show a stored run of this dataset instead (no Zenoh)"
    )
    p.add_argument(
        "--run",
        metavar="RUN_ID",
        help="the run to show (with --data: required unless the dataset has one run; "
        "live: the run the page opens)",
    )


def parse_http(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (an IPv4 address, ``[IPv6]`` or a host name) -> (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise UserError(f"--http {text!r}: expected HOST:PORT, e.g. {DEFAULT_HTTP}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not all(part.isalnum() or "-" in part for part in host.split(".")):
            raise UserError(f"--http {text!r}: bad host {host!r}") from None
    return host, int(port)


def cmd_dashboard(args: argparse.Namespace) -> int:
    # asyncio here, not at the top: every command imports this module to build its
    # parser, and asyncio alone is ~30 ms of a run's start
    import asyncio

    from bridge.dashboard.server import Dashboard, PortInUse, serve
    from bridge.dashboard.stored import StoredRun, StoredRunError
    from bridge.live.options import ZenohConfigError

    host, port = parse_http(args.http)
    stored, open_watcher = None, None
    if args.data is not None:
        if args.connect or args.listen or args.zenoh_config:
            raise UserError(
                "--data shows a stored run: it takes no --connect, --listen or --zenoh-config"
            )
        try:
            stored = StoredRun(args.data, args.run)
        except StoredRunError as exc:
            raise UserError(str(exc)) from None
    else:
        open_watcher = _watcher_opener(args)
    page = f"http://{host if ':' not in host else f'[{host}]'}:{{port}}/"
    if args.run and stored is None:
        page += "?run=" + urllib.parse.quote(args.run, safe="")

    def on_ready(_host: str, bound: int) -> None:
        what = f"stored run {stored.run_id}" if stored else "live runs over Zenoh"
        print(f"risknet dashboard: {page.format(port=bound)} ({what}); Ctrl-C stops", flush=True)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve(
            Dashboard(stored), host, port, open_watcher=open_watcher, on_ready=on_ready, stop=stop
        )

    try:
        asyncio.run(main())
    except (PortInUse, ZenohConfigError) as exc:
        raise UserError(str(exc)) from None
    print("risknet dashboard: stopped", file=sys.stderr)
    return 0


def _watcher_opener(args: argparse.Namespace):
    """Check the Zenoh options now (exit 2 on a bad one); open the session later."""
    from bridge.dashboard.live import LiveWatcher
    from bridge.live.bus import check_endpoints
    from bridge.live.options import ZenohConfigError

    try:
        check_endpoints("--connect", args.connect or ())
        check_endpoints("--listen", args.listen)
    except ZenohConfigError as exc:
        raise UserError(str(exc)) from None

    def open_watcher(notify):
        return LiveWatcher(
            connect=args.connect,
            listen=args.listen,
            config_file=args.zenoh_config,
            notify=notify,
        )

    return open_watcher
