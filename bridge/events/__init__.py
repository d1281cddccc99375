"""Long-tail event injection with ground truth (see README, "Long-tail events").

``risknet run SCENARIO --event KIND[:param=value,...]`` (repeatable) or
``RunSpec(events=(...))``: each event is a seeded object that waits for its
trigger, picks an actor and a target from live traffic, drives SUMO into the
conflict and records what it did in ``ROOT/events/scenario=S/run=R/``.
"""

from __future__ import annotations

from bridge.events.catalog import (
    KINDS,
    EventError,
    EventKind,
    EventSpec,
    catalogue,
    get_kind,
    parse_event,
    resolve_event,
    resolve_events,
)
from bridge.events.injector import (
    EVENTS_SCHEMA,
    LINK_GRACE_S,
    EventInjector,
    event_id,
    events_json,
)


class EventHookFactory:
    """A hook factory for ``execute_run``: runs ``events`` and writes the events table.

    ``execute_run`` adds one for ``RunSpec.events`` unless one is passed in
    ``hooks`` already; ``injector`` is the hook it made (for callers that need it).
    """

    def __init__(self, events: tuple[EventSpec, ...]) -> None:
        self.events = tuple(events)
        self.injector: EventInjector | None = None

    def __call__(self, context) -> EventInjector:
        from bridge.events.base import EventContext
        from bridge.store.layout import partition_dir
        from bridge.store.sinks import PartWriter

        folder = partition_dir(context.root, "events", context.spec.scenario, context.run_id)
        if folder.exists():
            raise FileExistsError(f"run {context.run_id} already has data under {folder}")
        ctx = EventContext(
            run_id=context.run_id,
            family=context.spec.scenario,
            scenario_params=dict(context.params),
            seed=int(context.spec.seed),
            step_length=float(context.spec.step_length),
            duration=float(context.spec.duration),
        )
        # one row group per part: every write is a finished file at once
        writer = PartWriter(folder, EVENTS_SCHEMA, row_groups_per_part=1)
        self.injector = EventInjector(ctx, self.events, writer=writer)
        return self.injector


def event_hook(events: tuple[EventSpec, ...]) -> EventHookFactory:
    return EventHookFactory(events)


__all__ = [
    "EVENTS_SCHEMA",
    "KINDS",
    "LINK_GRACE_S",
    "EventError",
    "EventHookFactory",
    "EventInjector",
    "EventKind",
    "EventSpec",
    "catalogue",
    "event_hook",
    "event_id",
    "events_json",
    "get_kind",
    "parse_event",
    "resolve_event",
    "resolve_events",
]
