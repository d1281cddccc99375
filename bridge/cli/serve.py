"""``risknet serve`` (the scoring service) and ``risknet router`` (a Zenoh router)."""

from __future__ import annotations

import argparse
import sys
import threading

from bridge.cli.common import UserError, positive_int

#: risknet serve listens here by default (runs use 7448, zenohd routers 7447)
SERVE_ENDPOINT = "tcp/127.0.0.1:7449"
ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


def _zenoh_arguments(p, default: str) -> None:
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=[],
        help=f"listen on ENDPOINT (default {default}, loopback only; "
        "tcp/0.0.0.0:PORT lets other machines in, with TLS: see docs/zenoh.md); repeatable",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=[],
        help="also join a Zenoh network there (a router); repeatable",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE.json5",
        help="a Zenoh config file (TLS, access control); --listen/--connect replace its endpoints",
    )


def add_serve_arguments(p) -> None:
    _zenoh_arguments(p, SERVE_ENDPOINT)
    p.add_argument("--config", metavar="FILE.toml", help="engine parameters (TOML)")
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="override one engine parameter (see 'risknet measures'); repeatable",
    )
    from bridge.serve.limits import MAX_AGENTS, MAX_FRAMES, MAX_PAYLOAD_BYTES

    p.add_argument(
        "--forecast",
        choices=("cv", "ca", "learned"),
        default=None,
        metavar="MODEL",
        help="also score risk_forecast (eq. 26-30) from the query's frames, oldest first "
        "on the 0.2 s grid: cv / ca (constant velocity / acceleration: one frame is "
        "enough) or learned (the predictor: agents seen in 2 or more frames)",
    )
    p.add_argument(
        "--max-agents",
        type=positive_int,
        default=MAX_AGENTS,
        help=f"agents per frame a query may carry (default {MAX_AGENTS})",
    )
    p.add_argument(
        "--max-frames",
        type=positive_int,
        default=MAX_FRAMES,
        help=f"frames per query (default {MAX_FRAMES})",
    )
    p.add_argument(
        "--max-bytes",
        type=positive_int,
        default=MAX_PAYLOAD_BYTES,
        help=f"payload bytes per query (default {MAX_PAYLOAD_BYTES})",
    )


def add_router_arguments(p) -> None:
    _zenoh_arguments(p, ROUTER_ENDPOINT)


def open_session(args: argparse.Namespace, default: str, mode: str, max_message: int = 0):
    """A Zenoh session for a long-lived service; one line and exit 2 if it cannot open."""
    import zenoh

    from bridge.live.bus import check_endpoints, one_line, zenoh_config
    from bridge.live.options import ZenohConfigError

    listen = args.listen or ([] if args.zenoh_config else [default])
    try:
        check_endpoints("--listen", listen)
        check_endpoints("--connect", args.connect)
        cfg = zenoh_config(
            connect=args.connect, listen=listen, config_file=args.zenoh_config, mode=mode
        )
        if mode == "router":  # whatever the file says: this process is the router
            cfg.insert_json5("mode", '"router"')
        if max_message:  # Zenoh itself refuses bigger messages before buffering them
            cfg.insert_json5("transport/link/rx/max_message_size", str(max_message))
        session = zenoh.open(cfg)
    except ZenohConfigError as exc:
        raise UserError(str(exc)) from None
    except Exception as exc:
        raise UserError(f"zenoh: cannot open a session ({one_line(exc)})") from None
    return session, listen


def _wait_forever() -> None:
    """Until Ctrl-C or SIGTERM: the CLI's main takes SIGTERM as Ctrl-C, and the callers
    take the KeyboardInterrupt as the end of the service.

    Python runs signal handlers in the main thread, but the kernel may deliver the
    signal to any thread, here one of Zenoh's; a main thread blocked in a wait with no
    timeout is then never woken to run the handler, and the service outlived its
    SIGTERM (2 of 30 under load). So the wait wakes every half second."""
    forever = threading.Event()
    while True:
        forever.wait(SIGNAL_POLL_S)


#: [s] how long the main thread of a service may sleep before it looks for a signal
SIGNAL_POLL_S = 0.5


def cmd_serve(args: argparse.Namespace) -> int:
    from bridge.serve.limits import QueryLimits
    from bridge.serve.service import ScoreService
    from risknet.config import ConfigError, EngineConfig, load_config, with_overrides

    try:
        engine = load_config(args.config) if args.config else EngineConfig()
        engine = with_overrides(engine, args.set or [])
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    limits = QueryLimits(args.max_bytes, args.max_frames, args.max_agents)
    forecaster = None
    if args.forecast is not None:
        from bridge.sim.forecast import Forecaster
        from bridge.sim.spec import ForecastError

        try:
            forecaster = Forecaster(args.forecast, None)
        except ForecastError as exc:
            raise UserError(str(exc)) from None
    # room for the frames and Zenoh's framing; a larger message never reaches us
    session, listen = open_session(args, SERVE_ENDPOINT, "peer", args.max_bytes + 65536)
    service = ScoreService(session, engine, limits, forecaster=forecaster)
    where = ", ".join(listen + args.connect) or f"config {args.zenoh_config}"
    try:
        print(
            f"risknet serve: answering {service.key} on {where} (limits: "
            f"{limits.max_agents} agents/frame, {limits.max_frames} frames/query, "
            f"{limits.max_bytes} bytes); Ctrl-C stops",
            flush=True,
        )
        _wait_forever()
    except KeyboardInterrupt:
        pass  # the way a service ends
    finally:
        service.close()
        session.close()
        s = service.stats
        refused = sum(s.refused.values())
        print(f"risknet serve: {s.answered} answered, {refused} refused", file=sys.stderr)
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    session, listen = open_session(args, ROUTER_ENDPOINT, "router")
    where = ", ".join(listen + args.connect) or f"config {args.zenoh_config}"
    try:
        print(
            f"risknet router: routing on {where}; runs and subscribers join it with "
            f"--connect {listen[0] if listen else 'ENDPOINT'}; Ctrl-C stops",
            flush=True,
        )
        _wait_forever()
    except KeyboardInterrupt:
        pass  # the way a service ends
    finally:
        session.close()
    return 0
