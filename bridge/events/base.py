"""The event base class: trigger, actor/target selection, phases, measures, restore.

Life of an event (``phase``):

``pending``  waits for its trigger time ``at``, then looks every step for a
             suitable actor/target pair in live traffic (:meth:`Event.select`).
``setup``    a pair is chosen (``selected_time``); the event brings it into
             position (e.g. drives the actor alongside the ego). A setup that
             cannot finish (timeout, a vehicle left, an error from SUMO) releases
             the pair and the event goes back to ``pending`` (counted in
             ``attempts``; after ``max_attempts`` pairs it gives up, skipped).
``active``   the manoeuvre runs (``start_time``): the SUMO commands that make
             the conflict happen. Ends when the manoeuvre is complete plus a
             hold time, at a time limit, or when actor or target leaves the
             network (``end_time``, ``end_reason``).
``done``     every command is withdrawn: speed, speed mode, lane-change mode,
             lateral speed and junction-model parameters return to what the
             vehicle had before.

An event that never reaches ``active`` is reported as ``skipped`` with the
reason; one that did is ``fired``.

While ``active`` the event measures the actor-target pair after every step:
the 2-D box gap and the 2-D TTC of the oriented boxes at constant velocity
(:mod:`bridge.events.geometry`), their minima and when they happened, and
whether SUMO reported a collision between the two.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np

from bridge.events.catalog import EventSpec
from bridge.events.geometry import box_gap, box_ttc
from risknet.frame import AgentKind, Frame

#: SUMO defaults the events restore to when a read-back fails
DEFAULT_SPEED_MODE = 31
DEFAULT_LC_MODE = 1621
#: per-vehicle junction-model parameters SUMO lets TraCI change (the jm* probabilities
#: are vType attributes without a TraCI setter)
JM_KEYS = ("junctionModel.ignoreIDs", "junctionModel.ignoreTypes")

MOTOR_KINDS = (int(AgentKind.CAR), int(AgentKind.TRUCK), int(AgentKind.BUS))


@dataclass(frozen=True)
class EventContext:
    run_id: str
    family: str
    scenario_params: dict
    seed: int
    step_length: float
    duration: float


class View:
    """The latest Frame, indexed by agent id."""

    def __init__(self, frame: Frame) -> None:
        self.frame = frame
        self.index = {a: i for i, a in enumerate(frame.agent_id.tolist())}

    def __contains__(self, agent_id: str | None) -> bool:
        return agent_id in self.index

    def get(self, agent_id: str) -> dict | None:
        i = self.index.get(agent_id)
        if i is None:
            return None
        f = self.frame
        return {
            "id": agent_id,
            "kind": int(f.kind[i]),
            "x": float(f.x[i]),
            "y": float(f.y[i]),
            "vx": float(f.vx[i]),
            "vy": float(f.vy[i]),
            "heading": float(f.heading[i]),
            "speed": float(f.speed[i]),
            "accel": float(f.accel[i]),
            "length": float(f.length[i]),
            "width": float(f.width[i]),
            "lane": str(f.lane[i]),
            "lane_pos": float(f.lane_pos[i]),
        }

    def on_lanes(self, lanes: set[str], kinds=MOTOR_KINDS) -> list[dict]:
        """Agents on any of ``lanes`` (of the given kinds), sorted by id (deterministic)."""
        f = self.frame
        mask = np.isin(f.kind, np.array(kinds, dtype=np.int8)) & np.isin(
            f.lane.astype(str), np.array(sorted(lanes), dtype=str)
        )
        return [self.get(str(a)) for a in sorted(f.agent_id[mask].tolist())]


class Event:
    """Base class of the injectors; subclasses implement select/setup/control."""

    kind = ""
    setup_timeout = 15.0  # [s] to bring a chosen pair into position
    max_active = 25.0  # [s] longest manoeuvre
    hold = 3.0  # [s] after the manoeuvre completes, still measured
    # pairs tried before giving up: a setup that fails at once (an error, not a
    # timeout) would otherwise try a pair every step, a note each, for the whole run
    max_attempts = 25

    def __init__(self, event_id: str, index: int, spec: EventSpec, ctx: EventContext) -> None:
        self.event_id = event_id
        self.index = index
        self.spec = spec
        self.p = spec.values
        self.ctx = ctx
        # All event randomness: one generator per event, from the run seed and its index.
        self.rng = np.random.default_rng([int(ctx.seed), int(index)])
        self.phase = "pending"
        self.actor: str | None = None
        self.target: str | None = None
        self.others: list[str] = []
        self.attempts = 0
        self.selected_time: float | None = None
        self.start_time: float | None = None
        self.complete_time: float | None = None  # manoeuvre complete (hold follows)
        self.conflict_time: float | None = None
        self.end_time: float | None = None
        self.end_reason: str | None = None
        self.skip_reason: str | None = None
        self.min_gap = math.inf
        self.min_gap_time: float | None = None
        self.min_ttc = math.inf
        self.min_ttc_time: float | None = None
        self.collision = False
        self.collision_time: float | None = None
        self.linked_collisions = 0
        self.notes: list[str] = []
        # agents the event moves by position (moveToXY) this step, with the velocity
        # [m/s] it moves them at: SUMO's own speed of such an agent is its motion along
        # whatever lane it was mapped onto (bridge.sim.session.SumoSession.imposed_velocity)
        self.velocity: dict[str, tuple[float, float]] = {}
        self._saved: dict[str, dict] = {}
        self._lib = None

    # -- helpers for subclasses ----------------------------------------------

    def _pick(self, candidates: list):
        """One candidate chosen by the event's own seeded generator (None if there are none)."""
        if not candidates:
            return None
        return candidates[int(self.rng.integers(len(candidates)))]

    def involved(self) -> set[str]:
        return {a for a in (self.actor, self.target, *self.others) if a}

    def save(self, lib, vid: str, jm: bool = False) -> None:
        """Remember what we are about to change on vehicle ``vid``."""
        if vid in self._saved:
            return
        v = lib.vehicle
        saved = {
            "speed_mode": _try(lambda: v.getSpeedMode(vid), DEFAULT_SPEED_MODE),
            "lc_mode": _try(lambda: v.getLaneChangeMode(vid), DEFAULT_LC_MODE),
            "max_speed_lat": _try(lambda: v.getMaxSpeedLat(vid), None),
            "jm": {},
        }
        if jm:
            for key in JM_KEYS:
                saved["jm"][key] = _try(lambda k=key: v.getParameter(vid, k), "") or ""
        self._saved[vid] = saved

    def restore(self, lib) -> None:
        """Withdraw every command given to any vehicle of this event (those still present)."""
        present = set(lib.vehicle.getIDList())
        v = lib.vehicle
        for vid, saved in self._saved.items():
            if vid not in present:
                continue
            _try(lambda vid=vid: v.setSpeed(vid, -1), None)
            _try(lambda vid=vid, s=saved: v.setSpeedMode(vid, s["speed_mode"]), None)
            _try(lambda vid=vid, s=saved: v.setLaneChangeMode(vid, s["lc_mode"]), None)
            if saved["max_speed_lat"] is not None:
                _try(lambda vid=vid, s=saved: v.setMaxSpeedLat(vid, s["max_speed_lat"]), None)
            for key, value in saved["jm"].items():
                _try(lambda vid=vid, k=key, val=value: v.setParameter(vid, k, val), None)
        self._saved.clear()

    # -- what subclasses implement -------------------------------------------
    def select(self, lib, view: View, t: float) -> bool:
        """Choose actor/target (and others) from live traffic; True when found."""
        raise NotImplementedError

    def setup(self, lib, view: View, t: float) -> str | tuple[str, str] | None:
        """One setup step; return "start" to begin the manoeuvre, "abort" (or ("abort",
        why)) to give up on the pair."""
        return "start"

    def begin(self, lib, view: View, t: float) -> None:
        """The first manoeuvre commands."""

    def control(self, lib, view: View, t: float) -> bool:
        """One manoeuvre step; return True once the manoeuvre is complete."""
        return True

    def cleanup(self, lib) -> None:
        """Extra cleanup (e.g. remove a person the event created)."""

    # -- driven by the injector ----------------------------------------------
    def before_step(self, lib, view: View | None, t: float) -> None:
        self._lib = lib
        if self.phase == "done" or view is None:
            return
        if self.phase == "pending":
            if t + 1e-9 < float(self.p["at"]):
                return
            if self.select(lib, view, t):
                self.phase = "setup"
                self.selected_time = t
                self.attempts += 1
            else:
                return
        if self.phase == "setup":
            missing = self._missing(view)
            verdict = "abort" if missing else self.setup(lib, view, t)
            reason = f"{missing} left the network" if missing else "setup timed out"
            if isinstance(verdict, tuple):  # ("abort", why): the setup gave up itself
                verdict, reason = verdict
            if verdict is None and t - self.selected_time > self.setup_timeout:
                verdict = "abort"
            if verdict == "abort":
                self.release(lib, reason)
                return
            if verdict == "start":
                self.phase = "active"
                self.start_time = t
                self.begin(lib, view, t)
            return
        if self.phase == "active":
            missing = self._missing(view)
            if missing:
                self.finish(lib, t, f"{missing} left the network")
                return
            if self.complete_time is None:
                if self.control(lib, view, t):
                    self.complete_time = t
            if self.complete_time is not None and t - self.complete_time >= self.hold:
                self.finish(lib, t, "collision" if self.collision else "completed")
            elif t - self.start_time >= self.max_active:
                self.finish(lib, t, "time limit")

    def release(self, lib, why: str, quiet: bool = False) -> None:
        """Give the chosen pair back (its setup cannot finish) and look for another:
        the pair's commands withdrawn, ``why`` noted. ``quiet``: withdrawing may fail
        too (a vehicle gone), as after an error in the setup itself."""
        self.notes.append(f"attempt {self.attempts} at t={self.selected_time:.1f} s: {why}")
        for undo in (self.restore, self.cleanup):
            if quiet:
                with contextlib.suppress(Exception):
                    undo(lib)
            else:
                undo(lib)
        self._saved.clear()  # a restore cut short must not replay these on the next pair
        self.actor, self.target, self.others = None, None, []
        self.selected_time = None
        self.phase = "pending"
        if self.attempts >= self.max_attempts:
            self.phase = "done"
            # (end_of_run adds the notes, one per attempt)
            self.skip_reason = f"gave up after {self.attempts} pairs could not be set up"

    def _missing(self, view: View) -> str | None:
        if self.actor is not None and self.actor not in view:
            return "actor"
        if self.target is not None and self.target not in view:
            return "target"
        return None

    def finish(self, lib, t: float, reason: str) -> None:
        if self.phase == "done":
            return
        if self.phase == "active":
            self.end_time = t
            self.end_reason = reason
        self.phase = "done"
        if lib is not None:
            self.restore(lib)
            self.cleanup(lib)

    def measure(self, view: View, t: float, collisions) -> None:
        """After a step: minima of gap and TTC of the pair; collisions between them."""
        if self.phase != "active":
            return
        for c in collisions:
            if {c.collider, c.victim} == {self.actor, self.target} and not self.collision:
                self.collision = True
                self.collision_time = t
        a, b = view.get(self.actor), view.get(self.target)
        if a is None or b is None:
            return
        gap = box_gap(a, b)
        ttc = box_ttc(a, b)
        if gap < self.min_gap:
            self.min_gap, self.min_gap_time = gap, t
        if ttc < self.min_ttc:
            self.min_ttc, self.min_ttc_time = ttc, t

    def end_of_run(self, t: float) -> None:
        if self.phase == "pending":
            self.skip_reason = (
                f"no suitable actor/target pair between t={float(self.p['at']):g} s and the "
                f"end of the run (t={t:g} s)"
            )
        elif self.phase == "setup":
            self.skip_reason = f"the run ended while the chosen pair was being set up (t={t:g} s)"
        if self.phase == "active":
            self.end_time = t
            self.end_reason = "run ended"
        if self.notes and self.skip_reason:
            self.skip_reason += "; " + "; ".join(self.notes)
        self.phase = "done"

    @property
    def status(self) -> str:
        return "fired" if self.start_time is not None else "skipped"

    def row(self) -> dict:
        if self.collision:
            conflict = self.collision_time
        elif math.isfinite(self.min_ttc):
            conflict = self.min_ttc_time
        else:
            conflict = self.min_gap_time
        return {
            "event_id": self.event_id,
            "event_index": self.index,
            "kind": self.kind,
            "params": _json(self.p),
            "status": self.status,
            "reason": self.skip_reason if self.status == "skipped" else self.end_reason,
            "trigger_time": float(self.p["at"]),
            "selected_time": self.selected_time,
            "start_time": self.start_time,
            "conflict_time": conflict if self.status == "fired" else None,
            "end_time": self.end_time,
            "actor": self.actor,
            "target": self.target,
            "others": _json(self.others),
            "attempts": self.attempts,
            "min_gap": _finite(self.min_gap),
            "min_gap_time": self.min_gap_time,
            "min_ttc": _finite(self.min_ttc),
            "min_ttc_time": self.min_ttc_time,
            "collision": self.collision,
            "collision_time": self.collision_time,
            "linked_collisions": self.linked_collisions,
            "notes": "; ".join(self.notes) if self.notes else None,
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _json(value) -> str:
    import json

    return json.dumps(value, sort_keys=True)


def _try(fn, default):
    try:
        return fn()
    except Exception:  # libsumo.TraCIException: the vehicle is gone or refuses
        return default
