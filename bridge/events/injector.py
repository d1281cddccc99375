"""The step hook that runs a run's events and writes their ground truth.

One :class:`EventInjector` per run holds every event of the run. Before each
step it lets each event act on the simulation (through the session's libsumo
handle); after each step it lets each event measure its actor-target pair and
links SUMO's new collisions to the event that caused them, and writes the row
of each fired event once it is settled: ended more than :data:`LINK_GRACE_S`
ago, so no later collision can be linked to it and nothing in its row can
change. Each such row is one finished part file of the ``events`` table at
once (a ``kill -9`` later keeps it); the rest are written when the run ends.
Rows are therefore in the order events settled: sort by ``event_index``.

Collision linking rule: a collision gets the ``event_id`` of the first event
(by index) that had chosen its pair (``selected_time`` <= collision time), has
not ended more than :data:`LINK_GRACE_S` before it, and counts the collider or
the victim among its actor, target or others. Collisions with no such event
keep ``event_id`` null.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa

from bridge.events.base import Event, EventContext, View
from bridge.events.catalog import EventSpec
from bridge.events.highway import BlockedLaneChange, CutIn, HardBrake, RearCutIn, SideMerge
from bridge.events.junction import FailedYield, PedestrianEmergence, RedLightRun

LINK_GRACE_S = 5.0

IMPLEMENTATIONS: dict[str, type[Event]] = {
    cls.kind: cls
    for cls in (
        CutIn,
        SideMerge,
        RearCutIn,
        BlockedLaneChange,
        HardBrake,
        FailedYield,
        RedLightRun,
        PedestrianEmergence,
    )
}

_DICT = pa.dictionary(pa.int32(), pa.string())

EVENTS_SCHEMA = pa.schema(
    [
        ("event_id", pa.string()),
        ("event_index", pa.int32()),
        ("kind", pa.string()),
        ("params", pa.string()),  # JSON of the resolved parameters
        ("status", pa.string()),  # fired | skipped
        ("reason", pa.string()),  # skipped: why; fired: how it ended
        ("trigger_time", pa.float64()),
        ("selected_time", pa.float64()),
        ("start_time", pa.float64()),
        ("conflict_time", pa.float64()),
        ("end_time", pa.float64()),
        ("actor", pa.string()),
        ("target", pa.string()),
        ("others", pa.string()),  # JSON list
        ("attempts", pa.int32()),
        ("min_gap", pa.float64()),
        ("min_gap_time", pa.float64()),
        ("min_ttc", pa.float64()),
        ("min_ttc_time", pa.float64()),
        ("collision", pa.bool_()),
        ("collision_time", pa.float64()),
        ("linked_collisions", pa.int32()),
        ("notes", pa.string()),
    ]
)


def event_id(index: int) -> str:
    return f"e{index}"


def events_json(events: tuple[EventSpec, ...]) -> str:
    """The run's events for ``runs.parquet`` (``events`` column)."""
    import json

    return json.dumps(
        [{"event_id": event_id(k), **ev.to_dict()} for k, ev in enumerate(events)],
        sort_keys=True,
    )


class EventInjector:
    """A StepHook (see bridge.sim.run): runs the events, links collisions, writes the table."""

    def __init__(self, ctx: EventContext, events: tuple[EventSpec, ...], writer=None) -> None:
        self.ctx = ctx
        self.events = [
            IMPLEMENTATIONS[spec.kind](event_id(k), k, spec, ctx) for k, spec in enumerate(events)
        ]
        self.writer = writer
        self.view: View | None = None
        self.time = 0.0
        self._lib = None
        self._closed = False
        self._written: set[int] = set()  # event indices whose row is on disk

    @property
    def lockstep(self) -> bool:
        """Events decide each step on the last one's view (bridge.sim.run.StepHook)."""
        return bool(self.events)

    @property
    def needs_scores(self) -> bool:
        """Without events, ``after_step`` has nothing to do (bridge.sim.run.StepHook)."""
        return bool(self.events)

    def before_step(self, session, step: int) -> None:
        if not self.events:
            return
        lib = session.sumo
        self._lib = lib
        t = session.time
        for ev in self.events:
            try:
                ev.before_step(lib, self.view, t)
            except Exception as exc:  # a vehicle vanished between our checks and the call
                first_line = (str(exc).splitlines() or [""])[0][:120]
                if ev.phase == "setup":  # as a setup that cannot finish: try another pair
                    ev.release(lib, f"{type(exc).__name__}: {first_line}", quiet=True)
                elif ev.phase == "active":
                    ev.notes.append(f"t={t:.1f} s: {type(exc).__name__}: {exc}")
                    ev.finish(lib, t, "aborted: " + first_line)
                else:
                    raise
        # the agents moved by position this step go into the frame at the event's velocity
        session.imposed_velocity = {
            vid: v for ev in self.events if ev.phase == "active" for vid, v in ev.velocity.items()
        }

    def after_step(self, state, scores):
        if not self.events:
            return None
        self.view = View(state.frame)
        self.time = state.frame.time
        for ev in self.events:
            ev.measure(self.view, self.time, state.collisions)
        if self.writer is not None:
            self._write([ev for ev in self.events if self._settled(ev)])
        if not state.collisions:
            return None
        linked = []
        changed = False
        for c in state.collisions:
            owner = self._owner(c)
            if owner is not None:
                owner.linked_collisions += 1
                linked.append(dataclasses.replace(c, event_id=owner.event_id))
                changed = True
            else:
                linked.append(c)
        return dataclasses.replace(state, collisions=tuple(linked)) if changed else None

    def _owner(self, c) -> Event | None:
        for ev in self.events:
            if ev.selected_time is None or ev.selected_time > c.time + 1e-9:
                continue
            if ev.end_time is not None and c.time > ev.end_time + LINK_GRACE_S:
                continue
            if ev.phase == "pending":
                continue
            if c.collider in ev.involved() or c.victim in ev.involved():
                return ev
        return None

    def _settled(self, ev: Event) -> bool:
        """Fired, done, and past the linking grace: its row is final."""
        return (
            ev.phase == "done"
            and ev.start_time is not None
            and ev.end_time is not None
            and self.time > ev.end_time + LINK_GRACE_S
        )

    def _write(self, events: list[Event]) -> None:
        """The rows of ``events`` not written yet as one row group, their part finished now."""
        events = [ev for ev in events if ev.index not in self._written]
        if not events:
            return
        rows = [ev.row() for ev in events]
        columns = {name: _column(rows, name) for name in EVENTS_SCHEMA.names}
        columns["step"] = np.zeros(len(rows))  # PartWriter counts rows by "step"
        self.writer.append(columns)
        self.writer.flush()
        self._written.update(ev.index for ev in events)

    def close(self, status: str) -> None:
        if self._closed:
            return
        self._closed = True
        # The session is closed by now: nothing to withdraw in SUMO, only the record.
        for ev in self.events:
            ev.end_of_run(self.time)
        if self.writer is not None:
            self._write(self.events)
            self.writer.close()


def _column(rows, name):
    values = [r[name] for r in rows]
    return np.array(values, dtype=object)
