"""The options of ``risknet run`` for external control and real-time pacing."""

from __future__ import annotations

import argparse

from bridge.control.options import DEFAULT_CONTROLLER_TIMEOUT_S


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def _controller_key(text: str) -> str:
    """argparse type: a Zenoh key expression that names one controller."""
    from bridge.control.options import check_controller_key

    try:
        return check_controller_key(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_control_options(p) -> None:
    g = p.add_argument_group("external control over Zenoh (docs/control.md)")
    g.add_argument(
        "--controller",
        type=_controller_key,
        metavar="KEYEXPR",
        help="lock-step: after each step, query KEYEXPR (one key, no wildcards) with the "
        "step's agents and pairs and apply the commands it replies with before the next step",
    )
    g.add_argument(
        "--controller-timeout",
        type=_positive,
        default=DEFAULT_CONTROLLER_TIMEOUT_S,
        metavar="S",
        help=f"seconds to wait for the controller's reply (default "
        f"{DEFAULT_CONTROLLER_TIMEOUT_S:g}); none in time ends the run, exit 2",
    )
    g.add_argument(
        "--realtime",
        type=_positive,
        nargs="?",
        const=1.0,
        default=None,
        metavar="FACTOR",
        help="pace simulated time to the wall clock (1 = real time, the default "
        "FACTOR; 2 = twice as fast); status messages report the achieved factor and lag",
    )


def control_hooks(args: argparse.Namespace, bus, live_sinks: list) -> tuple:
    """The hook factories of a run: free-running control whenever it publishes over
    Zenoh, lock-step with --controller, pacing with --realtime."""
    from bridge.cli.common import UserError
    from bridge.control import control_hook_factory, realtime_hook_factory

    controller = getattr(args, "controller", None)
    realtime = getattr(args, "realtime", None)
    if controller is not None and bus is None:
        raise UserError("--controller talks over Zenoh: drop --no-zenoh")
    hooks = []

    def into_status(fields: dict, run_id: str | None = None) -> None:
        """Into the status messages of the run's sinks (all of them without ``run_id``:
        ``--realtime`` is for ``run``, one run)."""
        for sink in live_sinks:
            if run_id is None or sink.run_id == run_id:
                sink.status_extra.update(fields)

    if bus is not None:

        def report_control(run_id: str, fields: dict) -> None:
            into_status(fields, run_id)

        timeout = getattr(args, "controller_timeout", DEFAULT_CONTROLLER_TIMEOUT_S)
        hooks.append(control_hook_factory(bus.session, controller, timeout, report=report_control))
    if realtime is not None:
        hooks.append(realtime_hook_factory(realtime, into_status))
    return tuple(hooks)
