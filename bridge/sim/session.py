"""The libsumo session: the one place that starts SUMO, steps it and reads its state.

libsumo holds one simulation per process (a second ``start`` silently
replaces the first), so :class:`SumoSession` is the only owner of it and
parallel runs are separate processes.

Each step the session reads every vehicle's and every person's state through
subscriptions (subscribed once, when the agent departs) and returns a
:class:`risknet.frame.Frame`: box centres (SUMO reports the front bumper),
heading in radians math convention (SUMO: degrees, 0 = north, clockwise),
the velocity vector, sizes, mass by kind, lane and the lane's speed limit.
Collisions come from ``simulation.getCollisions()``.

Everything SUMO prints while the session is open goes to ``log_path`` (the
C++ core writes to file descriptor 2, which is pointed there), so progress
bars stay readable and a start that SUMO refuses can be reported with SUMO's
own words.
"""

from __future__ import annotations

import math
import os
import sys
import time as wallclock
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter
from pathlib import Path

import numpy as np

# traci.constants holds the variable ids; libsumo has no constants module.
from traci import constants as tc

from bridge.sim.nogil_step import NogilStep
from risknet.frame import DEFAULT_MASS_KG, AgentKind, Frame

VEHICLE_VARS = (
    tc.VAR_POSITION,
    tc.VAR_SPEED,
    tc.VAR_ANGLE,
    tc.VAR_ACCELERATION,
    tc.VAR_LANE_ID,
    tc.VAR_LANEPOSITION,
    tc.VAR_LEADER,
)
# SUMO's leader search looks this far ahead [m]; beyond it a vehicle has no leader.
LEADER_LOOKAHEAD_M = 200.0
PERSON_VARS = (tc.VAR_POSITION, tc.VAR_SPEED, tc.VAR_ANGLE, tc.VAR_LANE_ID, tc.VAR_LANEPOSITION)
_POSITION = itemgetter(tc.VAR_POSITION)
_SPEED = itemgetter(tc.VAR_SPEED)
_ANGLE = itemgetter(tc.VAR_ANGLE)
_LANE = itemgetter(tc.VAR_LANE_ID)
_LANE_POSITION = itemgetter(tc.VAR_LANEPOSITION)
_ACCELERATION = itemgetter(tc.VAR_ACCELERATION)
_LEADER = itemgetter(tc.VAR_LEADER)
_PEDESTRIAN = int(AgentKind.PEDESTRIAN)

# SUMO vehicle classes -> our agent kinds. Anything unlisted counts as a car.
_VCLASS_KIND = {
    "truck": AgentKind.TRUCK,
    "trailer": AgentKind.TRUCK,
    "bus": AgentKind.BUS,
    "coach": AgentKind.BUS,
    "tram": AgentKind.BUS,
    "motorcycle": AgentKind.MOTORCYCLE,
    "moped": AgentKind.MOTORCYCLE,
    "bicycle": AgentKind.BICYCLE,
    "scooter": AgentKind.BICYCLE,
    "pedestrian": AgentKind.PEDESTRIAN,
}


def kind_of_vclass(vclass: str) -> AgentKind:
    return _VCLASS_KIND.get(vclass, AgentKind.CAR)


def sumo_home() -> str:
    """SUMO_HOME of the eclipse-sumo wheel (located lazily, not at import)."""
    import sumo

    return sumo.SUMO_HOME


def sumo_binary() -> str:
    return os.path.join(sumo_home(), "bin", "sumo")


class SumoError(RuntimeError):
    """SUMO refused to start or failed while stepping; the message is SUMO's, on one line."""


@dataclass(frozen=True)
class Collision:
    step: int
    time: float
    collider: str
    victim: str
    collider_type: str
    victim_type: str
    collider_speed: float
    victim_speed: float
    type: str
    lane: str
    pos: float
    event_id: str | None = None  # the injected event that caused it (set by bridge.events)


@dataclass(frozen=True)
class StepState:
    frame: Frame
    collisions: tuple[Collision, ...]
    # the step's forecast (risknet.probabilistic.ModeForecast), on forecast steps of a
    # run with RunSpec.forecast (bridge.sim.forecast); None otherwise
    forecast: object | None = None


def build_sumo_command(
    *,
    net_file: str,
    route_files: tuple[str, ...],
    additional_files: tuple[str, ...] = (),
    scenario_options: tuple[str, ...] = (),
    step_length: float,
    seed: int,
    duration: float,
    extra_args: tuple[str, ...] = (),
) -> list[str]:
    """The whole SUMO command line, built in this one place.

    ``extra_args`` (the user's ``--sumo-args``) come last, unchanged, so a
    user keeps every SUMO output and device.
    """
    command = [sumo_binary(), "--net-file", net_file]
    if route_files:
        command += ["--route-files", ",".join(route_files)]
    if additional_files:
        command += ["--additional-files", ",".join(additional_files)]
    command += list(scenario_options)
    command += [
        "--step-length", f"{step_length:g}",
        "--seed", str(int(seed)),
        "--begin", "0",
        "--end", f"{duration:g}",
        "--no-step-log", "true",
        # Collisions are data here: keep both vehicles, check junctions too,
        # and count contact only (no minGap safety margin).
        "--collision.action", "warn",
        "--collision.check-junctions", "true",
        "--collision.mingap-factor", "0",
    ]  # fmt: skip
    command += list(extra_args)
    return command


class _StderrToFile:
    """Point file descriptor 2 at a file while SUMO runs; restore it afterwards."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._saved: int | None = None

    @property
    def saved_fd(self) -> int | None:
        """The stderr that was there before (None when nothing is redirected)."""
        return self._saved

    def __enter__(self) -> _StderrToFile:
        if self.path is None:
            return self
        sys.stderr.flush()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._saved = os.dup(2)
        os.dup2(fd, 2)
        os.close(fd)
        return self

    def restore(self) -> None:
        if self._saved is not None:
            sys.stderr.flush()
            os.dup2(self._saved, 2)
            os.close(self._saved)
            self._saved = None

    def __exit__(self, *exc) -> None:
        self.restore()


def _sumo_errors(log_path: Path | None) -> str:
    if log_path is None or not log_path.exists():
        return ""
    lines = log_path.read_text(encoding="utf-8", errors="replace").splitlines()
    errors: list[str] = []
    for k, line in enumerate(lines):
        if line.startswith("Error:"):
            errors.append(line.removeprefix("Error:").strip())
            # SUMO continues an error on indented lines.
            for more in lines[k + 1 :]:
                if not more.startswith(" "):
                    break
                errors.append(more.strip())
    return " ".join(e for e in errors if e)


class _UnsubscribeOnRemove:
    """A libsumo domain (``vehicle``, ``person``) whose ``remove`` unsubscribes first.

    libsumo 1.28 fails the ``simulationStep`` after a subscribed vehicle was removed
    ("Vehicle 'x' is not known"), and by then the simulation has advanced and that
    step's subscription results are cut short (a 93-vehicle step returned 86), so
    the run cannot go on. Every other call goes to the domain unchanged.
    """

    def __init__(self, domain) -> None:
        self._domain = domain

    def __getattr__(self, name):
        return getattr(self._domain, name)

    def remove(self, object_id: str, *args, **kwargs):
        try:
            self._domain.unsubscribe(object_id)
        except Exception:  # not subscribed (not departed yet): nothing to drop
            pass
        return self._domain.remove(object_id, *args, **kwargs)


class _HookHandle:
    """What ``SumoSession.sumo`` hands to hooks: the libsumo module, with removal safe."""

    def __init__(self, libsumo) -> None:
        self._libsumo = libsumo
        self.vehicle = _UnsubscribeOnRemove(libsumo.vehicle)
        self.person = _UnsubscribeOnRemove(libsumo.person)

    def __getattr__(self, name):
        return getattr(self._libsumo, name)


class SumoSession:
    """Owns the process's libsumo simulation. ``close()`` is safe to call twice."""

    def __init__(
        self,
        command: list[str],
        *,
        log_path: str | Path | None = None,
        mass_kg=None,
        release_gil: bool = True,
    ) -> None:
        self.command = list(command)
        self.release_gil = release_gil  # step without the GIL where libsumo allows it
        self.log_path = Path(log_path) if log_path is not None else None
        self._mass = np.array(
            [(mass_kg or DEFAULT_MASS_KG)[k] for k in AgentKind], dtype=np.float64
        )
        self._redirect = _StderrToFile(self.log_path)
        self._open = False
        self._step = 0
        self._dt = float("nan")
        # Per-agent constants, read once at departure: kind, length, width, minGap.
        self._static: dict[str, tuple[int, float, float, float]] = {}
        self._lane_limit: dict[str, float] = {}
        self._person_speed: dict[str, float] = {}
        self._colliding: set[tuple[str, str]] = set()
        self.teleports = 0
        # [s] wall time in SUMO's step, and in reading its results into a StepState
        self.sumo_time_s = 0.0
        self.last_sumo_cpu_s = 0.0  # [s] CPU time of SUMO's latest step
        self.state_time_s = 0.0
        self.last_time = 0.0  # [s] simulation time after the latest step
        self.departed_by_kind: Counter[int] = Counter()
        # Called with SUMO's message when a GIL-free step fails; the process exits
        # afterwards (bridge.sim.nogil_step). The run registers its clean-up here.
        self.on_fatal: list[Callable[[str], None]] = []
        self._nogil: NogilStep | None = None
        # ids of the agents an external controller drives (bridge.control keeps it):
        # marked in each Frame's ``controlled``
        self.controlled: set[str] = set()
        # {agent id: (vx, vy) [m/s]} for the next step, from a hook that moves agents by
        # position (bridge.events: a pedestrian stepping out): SUMO reports such an agent's
        # motion along the lane it mapped it onto, not its own
        self.imposed_velocity: dict[str, tuple[float, float]] = {}

    # -- lifecycle -------------------------------------------------------
    def start(self) -> None:
        import libsumo

        self._redirect.__enter__()
        try:
            libsumo.start(self.command)
        except Exception as exc:  # libsumo raises TraCIException / FatalTraCIError
            self._redirect.restore()
            message = _sumo_errors(self.log_path) or str(exc) or type(exc).__name__
            raise SumoError(f"SUMO refused to start: {message}") from None
        self._open = True
        self._dt = libsumo.simulation.getDeltaT()
        self._libsumo = libsumo
        self._handle = _HookHandle(libsumo)
        self._nogil = NogilStep.bind() if self.release_gil else None
        if self._nogil is not None:
            self._nogil.on_fatal = self._fatal
            self._nogil.stderr_fd = self._redirect.saved_fd

    @property
    def releases_gil(self) -> bool:
        """True when SUMO's step lets other threads run (see bridge.sim.nogil_step)."""
        return self._nogil is not None

    def _fatal(self, message: str) -> None:
        self._open = False  # libsumo is mid-step and broken: nothing may call it now
        for callback in self.on_fatal:
            callback(message)

    def close(self) -> None:
        if self._open:
            self._open = False
            try:
                self._libsumo.close()
            finally:
                self._redirect.restore()
        else:
            self._redirect.restore()

    def __enter__(self) -> SumoSession:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def sumo(self):
        """The libsumo module of this open session, for hooks that act on the simulation
        (events). Starting, stepping and closing stay with the session. Its
        ``vehicle.remove`` and ``person.remove`` drop the session's subscription first
        (see :class:`_HookHandle`)."""
        if not self._open:
            raise SumoError("the SUMO session is not running")
        return self._handle

    @property
    def step_length(self) -> float:
        return self._dt

    @property
    def time(self) -> float:
        return self._libsumo.simulation.getTime()

    def expected_agents_left(self) -> int:
        return self._libsumo.simulation.getMinExpectedNumber()

    # -- stepping --------------------------------------------------------
    def step(self) -> StepState:
        """Advance one step and return the state after it."""
        if not self._open:
            raise SumoError("the SUMO session is not running")
        sim = self._libsumo.simulation
        t0 = wallclock.perf_counter()
        c0 = wallclock.thread_time()
        try:
            if self._nogil is not None:
                self._nogil()
            else:
                self._libsumo.simulationStep()
        except Exception as exc:
            raise SumoError(_sumo_errors(self.log_path) or f"SUMO step failed: {exc}") from None
        # CPU time, not wall time: with the GIL released, the wall time would include
        # waiting to take it back from another thread
        self.last_sumo_cpu_s = wallclock.thread_time() - c0
        t1 = wallclock.perf_counter()
        self.sumo_time_s += t1 - t0
        self._step += 1
        self._track_departures_and_arrivals()
        self.teleports += sim.getStartingTeleportNumber()
        time = sim.getTime()
        self.last_time = time
        frame = self._frame(time)
        state = StepState(frame=frame, collisions=self._collisions(time))
        self.state_time_s += wallclock.perf_counter() - t1
        return state

    def _track_departures_and_arrivals(self) -> None:
        lib = self._libsumo
        for vid in lib.simulation.getDepartedIDList():
            lib.vehicle.subscribe(vid, VEHICLE_VARS, parameters={tc.VAR_LEADER: LEADER_LOOKAHEAD_M})
            kind = kind_of_vclass(lib.vehicle.getVehicleClass(vid))
            self._static[vid] = (
                int(kind),
                lib.vehicle.getLength(vid),
                lib.vehicle.getWidth(vid),
                lib.vehicle.getMinGap(vid),
            )
            self.departed_by_kind[int(kind)] += 1
        for pid in lib.simulation.getDepartedPersonIDList():
            lib.person.subscribe(pid, PERSON_VARS)
            self._static[pid] = (
                int(AgentKind.PEDESTRIAN),
                lib.person.getLength(pid),
                lib.person.getWidth(pid),
                0.0,
            )
            self.departed_by_kind[int(AgentKind.PEDESTRIAN)] += 1
        for vid in lib.simulation.getArrivedIDList():
            self._static.pop(vid, None)
        for pid in lib.simulation.getArrivedPersonIDList():
            self._static.pop(pid, None)
            self._person_speed.pop(pid, None)

    def _lane_limits(self, lanes: list[str]) -> np.ndarray:
        cache = self._lane_limit
        try:
            return np.fromiter(map(cache.__getitem__, lanes), np.float64, len(lanes))
        except KeyError:  # a lane first driven on this step
            for lane in set(lanes) - cache.keys():
                cache[lane] = self._libsumo.lane.getMaxSpeed(lane) if lane else math.nan
            return np.fromiter(map(cache.__getitem__, lanes), np.float64, len(lanes))

    def _frame(self, time: float) -> Frame:
        lib = self._libsumo
        vehicles = lib.vehicle.getAllSubscriptionResults()
        persons = lib.person.getAllSubscriptionResults()
        ids = [*vehicles, *persons]
        records = [*vehicles.values(), *persons.values()]
        n = len(ids)
        nv = len(vehicles)
        # The one unavoidable per-agent pass: unpacking SUMO's result dicts. Each
        # column is one ``fromiter`` over an ``itemgetter`` (C loops, no Python
        # bytecode per agent): about half the time of list comprehensions into
        # ``np.array`` at the small scenes' 10-40 agents, where this is a fixed
        # cost of every step.
        pos = np.fromiter(chain.from_iterable(map(_POSITION, records)), np.float64, 2 * n)
        pos = pos.reshape(n, 2)
        speed = np.fromiter(map(_SPEED, records), np.float64, n)
        angle = np.fromiter(map(_ANGLE, records), np.float64, n)
        lanes = list(map(_LANE, records))
        if self.imposed_velocity:
            row_of = {a: k for k, a in enumerate(ids)}
            for agent, (vx, vy) in self.imposed_velocity.items():
                k = row_of.get(agent)
                if k is not None:
                    speed[k] = math.hypot(vx, vy)
                    angle[k] = (90.0 - math.degrees(math.atan2(vy, vx))) % 360.0
        lane_pos = np.fromiter(map(_LANE_POSITION, records), np.float64, n)
        static = np.fromiter(chain.from_iterable(map(self._static.__getitem__, ids)),
                             np.float64, 4 * n).reshape(n, 4)  # fmt: skip
        accel = np.empty(n, dtype=np.float64)
        leader_id = np.full(n, "", dtype=object)
        leader_gap = np.full(n, math.nan, dtype=np.float64)
        if nv:
            accel[:nv] = np.fromiter(map(_ACCELERATION, vehicles.values()), np.float64, nv)
            # SUMO measures the leader distance from the front bumper + minGap.
            lead, dist = zip(*map(_LEADER, vehicles.values()), strict=True)
            leader_id[:nv] = lead
            has = leader_id[:nv] != ""
            leader_gap[:nv] = np.where(has, np.array(dist) + static[:nv, 3], math.nan)
        if n > nv:
            # SUMO has no acceleration for persons: difference the speed.
            now = speed[nv:].tolist()
            prev = np.fromiter(map(self._person_speed.get, persons, now), np.float64, n - nv)
            accel[nv:] = (speed[nv:] - prev) / self._dt
            self._person_speed.update(zip(persons, now, strict=True))

        kind = static[:, 0].astype(np.int8)
        # Contiguous copies: column views of `static` would make numba compile its
        # kernels a second time for strided arrays.
        length, width = np.ascontiguousarray(static[:, 1]), np.ascontiguousarray(static[:, 2])
        heading = np.deg2rad(90.0 - angle)
        heading = np.arctan2(np.sin(heading), np.cos(heading))
        cos_h, sin_h = np.cos(heading), np.sin(heading)
        # Vehicles: SUMO's position is the front bumper; move to the box centre. (A
        # plain int: numpy compares an IntEnum member several times slower.)
        pedestrian = kind == _PEDESTRIAN
        front_offset = 0.5 * length
        front_offset[pedestrian] = 0.0
        x = pos[:, 0] - front_offset * cos_h
        y = pos[:, 1] - front_offset * sin_h
        speed_limit = self._lane_limits(lanes)
        speed_limit[pedestrian] = math.nan
        return Frame(
            step=self._step,
            time=time,
            agent_id=np.array(ids, dtype=object),
            kind=kind,
            x=x,
            y=y,
            vx=speed * cos_h,
            vy=speed * sin_h,
            heading=heading,
            speed=speed,
            accel=accel,
            length=length,
            width=width,
            mass=self._mass[kind],
            lane=np.array(lanes, dtype=object),
            lane_pos=lane_pos,
            speed_limit=speed_limit,
            leader_id=leader_id,
            leader_gap=leader_gap,
            controlled=np.isin(ids, list(self.controlled)) if self.controlled else None,
        )

    def _collisions(self, time: float) -> tuple[Collision, ...]:
        # With collision.action=warn SUMO reports a collision on every step the
        # boxes still touch; keep only the step it starts.
        current = self._libsumo.simulation.getCollisions()
        active = {(c.collider, c.victim) for c in current}
        new = tuple(
            Collision(
                step=self._step,
                time=time,
                collider=c.collider,
                victim=c.victim,
                collider_type=c.colliderType,
                victim_type=c.victimType,
                collider_speed=c.colliderSpeed,
                victim_speed=c.victimSpeed,
                type=c.type,
                lane=c.lane,
                pos=c.pos,
            )
            for c in current
            if (c.collider, c.victim) not in self._colliding
        )
        self._colliding = active
        return new
