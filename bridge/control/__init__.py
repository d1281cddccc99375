"""External control of a run: commands from other processes over Zenoh, and pacing.

``commands`` (the format and its checks), ``driver`` (applying them to SUMO),
``hooks`` (lock-step controller, free-running subscriber, real-time pacer). The run
(``bridge.sim.run``) sees only step hooks; the factories below make them for it.
Contracts: docs/control.md.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from bridge.control.options import DEFAULT_CONTROLLER_TIMEOUT_S


def control_hook_factory(
    session,
    controller: str | None = None,
    timeout_s: float = DEFAULT_CONTROLLER_TIMEOUT_S,
    created: list | None = None,
    report: Callable[[str, dict], None] | None = None,
) -> Callable:
    """A hook factory for ``execute_run``: free-running control on ``session``, and
    lock-step with ``controller`` when given; ``created`` collects the hooks;
    ``report(run_id, fields)`` receives each run's control figures as they change."""

    from bridge.control.hooks import ControlHook

    def factory(context):
        run_report = None if report is None else functools.partial(report, context.run_id)
        hook = ControlHook(session, context.run_id, controller, timeout_s, run_report)
        if created is not None:
            created.append(hook)
        return hook

    return factory


def realtime_hook_factory(factor: float, report: Callable[[dict], None] | None = None):
    """A hook factory for ``execute_run`` pacing the run to ``factor`` x real time."""
    from bridge.control.hooks import RealtimePacer

    return lambda context: RealtimePacer(factor, report)


__all__ = ["control_hook_factory", "realtime_hook_factory"]
