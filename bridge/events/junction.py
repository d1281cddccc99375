"""Junction injectors: failed_yield (intersection, roundabout), red_light_run, pedestrian_emergence.

Timing. A failed yield or a red-light run is only a conflict if the actor
arrives where its path crosses the foe's while the foe is there. These
events estimate the conflict point (intersection: where the two approach
lines cross, or the actor's exit line for a left-turner; roundabout: the
entry node, where the entry lane meets the ring), each vehicle's remaining
distance to it, and steer the actor's speed every step so that its front
arrives ``time_gap`` seconds after the foe's (``setSpeed``). The actor's
speed mode ignores right of way (55) or red lights too (39) and its
junction-model parameter ``junctionModel.ignoreIDs`` names the foe, so its
driver does not see the foe at the junction (SUMO lets TraCI set only
ignoreIDs/ignoreTypes per vehicle; the jm* probabilities are vType
attributes). The foe is left alone: it reacts as SUMO's driver model does.

Pedestrians. ``pedestrian_emergence`` creates a person on the sidewalk at
the crossing of the target's arm and moves it across (``person.moveToXY``
with keepRoute=6: exact position, permissions ignored) at ``walk_speed``,
starting so that the target, at its current speed, is ``time_to_arrival``
seconds from the pedestrian's path when the pedestrian steps into its lane.
On the junction area SUMO maps the person onto the internal lanes, so
drivers see it and collisions register (type junctionPedestrian).
"""

from __future__ import annotations

import math

import numpy as np

from bridge.events.approaches import Approaches
from bridge.events.base import DEFAULT_SPEED_MODE, MOTOR_KINDS, Event, View

ARM_DIRS = {"W": (-1.0, 0.0), "E": (1.0, 0.0), "N": (0.0, 1.0), "S": (0.0, -1.0)}
OPPOSITE = {"W": "E", "E": "W", "N": "S", "S": "N"}


def _turn(a: str, b: str) -> str:
    if b == OPPOSITE.get(a):
        return "straight"
    ax, ay = ARM_DIRS[a]
    bx, by = ARM_DIRS[b]
    return "left" if (-ax) * by - (-ay) * bx > 0.5 else "right"


def _cross(p, d, q, e):
    """Intersection of lines p + s d and q + u e (None if parallel)."""
    den = d[0] * e[1] - d[1] * e[0]
    if abs(den) < 1e-9:
        return None
    s = ((q[0] - p[0]) * e[1] - (q[1] - p[1]) * e[0]) / den
    return (p[0] + s * d[0], p[1] + s * d[1])


#: SUMO's signal state letters (TraCI's link states)
_SIGNAL_LABELS = {"r": "red", "y": "yellow", "u": "red-yellow", "G": "green", "g": "green",
                  "s": "green right turn", "o": "off, blinking", "O": "off"}  # fmt: skip


def _signal(lib, vid: str) -> str | None:
    """The state of the next traffic light link on ``vid``'s way (None if none)."""
    try:
        tls = lib.vehicle.getNextTLS(vid)
    except Exception:
        return None
    return tls[0][3] if tls else None


class _Shapes:
    def __init__(self, lib) -> None:
        self.lib = lib
        self._shape: dict[str, tuple] = {}
        self._length: dict[str, float] = {}

    def shape(self, lane: str):
        if lane not in self._shape:
            self._shape[lane] = tuple(self.lib.lane.getShape(lane))
        return self._shape[lane]

    def length(self, lane: str) -> float:
        if lane not in self._length:
            self._length[lane] = self.lib.lane.getLength(lane)
        return self._length[lane]

    def end_line(self, lane: str):
        pts = self.shape(lane)
        (x0, y0), (x1, y1) = pts[-2], pts[-1]
        return (x1, y1), (x1 - x0, y1 - y0)

    def start_line(self, lane: str):
        pts = self.shape(lane)
        (x0, y0), (x1, y1) = pts[0], pts[1]
        return (x0, y0), (x1 - x0, y1 - y0)


def _front_xy(a: dict) -> tuple[float, float]:
    h = a["heading"]
    half = 0.5 * a["length"]
    return a["x"] + half * math.cos(h), a["y"] + half * math.sin(h)


def _ahead_of_front(a: dict, point) -> float:
    """[m] from ``a``'s front to ``point`` along its heading (negative once past it)."""
    fx, fy = _front_xy(a)
    h = a["heading"]
    return (point[0] - fx) * math.cos(h) + (point[1] - fy) * math.sin(h)


class _JunctionEvent(Event):
    speed_mode = 55  # ignore right of way
    hold = 3.0
    max_active = 20.0

    def _shapes(self, lib) -> _Shapes:
        if not hasattr(self, "_shape_cache"):
            self._shape_cache = _Shapes(lib)
        return self._shape_cache

    def _approaches(self) -> Approaches:
        if not hasattr(self, "_approach_cache"):
            self._approach_cache = Approaches(self.ctx.family, self.ctx.scenario_params)
        return self._approach_cache

    def _lanes(self, lib, edges) -> set[str]:
        # looked up once per edge list: a city has hundreds of approach edges
        cache = self.__dict__.setdefault("_lane_cache", {})
        key = tuple(edges)
        if key not in cache:
            cache[key] = {f"{e}_{k}" for e in edges for k in range(lib.edge.getLaneNumber(e))}
        return cache[key]

    def _approaching(self, lib, view: View, edges, min_speed=2.0, d_range=(8.0, 70.0)):
        """Motor vehicles on the given approach edges, first in their lane, with their info
        and the junction, the arm they come from (``arm``) and the arm they take
        (``dest``)."""
        sh = self._shapes(lib)
        lanes = self._lanes(lib, edges)
        appr = self._approaches()
        out = []
        for a in view.on_lanes(lanes, MOTOR_KINDS):
            if a["speed"] < min_speed:
                continue
            d_stop = sh.length(a["lane"]) - a["lane_pos"]
            if not d_range[0] <= d_stop <= d_range[1]:
                continue
            try:
                leader = lib.vehicle.getLeader(a["id"], d_stop + 15.0)
                route = lib.vehicle.getRoute(a["id"])
                idx = lib.vehicle.getRouteIndex(a["id"])
            except Exception:
                continue
            if leader and leader[0]:
                continue  # someone is between it and the junction
            if idx + 1 >= len(route):
                continue
            a = dict(a, d_stop=d_stop, edge=route[idx], next_edge=route[idx + 1])
            if self.ctx.family != "roundabout":  # its entries lead onto the ring, not an arm
                come, go = appr.arm_in(route[idx]), appr.arm_out(route[idx + 1])
                if come is None or go is None or come[0] != go[0]:
                    continue
                a.update(junction=come[0], arm=come[1], dest=go[1])
            out.append(a)
        return out

    # The actor's distance to the conflict point and its speed command.
    def _distance_to_point(self, a: dict, approach_lane: str, stop) -> float:
        """[m] from ``a``'s front to the conflict point: along its approach lane and on
        from its stop line, or inside the junction in a straight line (negative once
        past the point)."""
        px, py = self.point
        if a["lane"] == approach_lane:
            return (
                self._shapes(self._lib).length(a["lane"])
                - a["lane_pos"]
                + math.hypot(px - stop[0], py - stop[1])
            )
        along = _ahead_of_front(a, self.point)
        if along < 0:
            return along
        fx, fy = _front_xy(a)
        return math.hypot(px - fx, py - fy)

    def _actor_distance(self, view: View) -> float:
        return self._distance_to_point(view.get(self.actor), self.actor_lane, self.actor_stop)

    def _foe_distance(self, view: View) -> float:
        return self._distance_to_point(view.get(self.target), self.foe_lane, self.foe_stop)

    def _arrange(self, lib) -> None:
        self.save(lib, self.actor, jm=True)
        v = lib.vehicle
        v.setSpeedMode(self.actor, self.speed_mode)
        v.setLaneChangeMode(self.actor, 0)
        # the actor's driver does not see the chosen foe at the junction
        v.setParameter(self.actor, "junctionModel.ignoreIDs", self.target)

    def begin(self, lib, view, t):
        self.foe_at_point: float | None = None  # [s] when the foe's front reached it
        self._arrange(lib)
        self.control(lib, view, t)

    def control(self, lib, view, t):
        d_a = self._actor_distance(view)
        if d_a < -1.0:
            lib.vehicle.setSpeed(self.actor, -1)
            return True  # the actor's front is past the conflict point
        b = view.get(self.target)
        d_f = self._foe_distance(view)
        if d_f <= 0.0 and self.foe_at_point is None:
            self.foe_at_point = t
        if self.foe_at_point is not None:
            # the foe was there at a fixed time: the actor aims at that time + time_gap
            # (timed from now on every step, its goal kept moving away and it crept)
            t_f = self.foe_at_point - t
        else:
            t_f = d_f / max(b["speed"], 1.0)
        want = max(t_f + float(self.p["time_gap"]), 0.3)
        v = min(max(d_a / want, 2.0), self.v_max)
        if d_a < 20.0:
            v = max(v, float(self.p.get("entry_speed", 0.0)))
        lib.vehicle.setSpeed(self.actor, v)
        return False

    @staticmethod
    def _distances(sh, actor: dict, foe: dict, point) -> tuple[float, float]:
        """[m] of the actor and the foe to the conflict point, along their lanes' ends."""
        stop_a, stop_f = sh.shape(actor["lane"])[-1], sh.shape(foe["lane"])[-1]
        d_a = actor["d_stop"] + math.hypot(point[0] - stop_a[0], point[1] - stop_a[1])
        d_f = foe["d_stop"] + math.hypot(point[0] - stop_f[0], point[1] - stop_f[1])
        return d_a, d_f

    def _can_meet(self, sh, actor: dict, foe: dict, point) -> bool:
        """Can the actor reach the conflict point as a moving foe does (see _feasible)?"""
        if foe["speed"] < 4.0:
            return False
        return self._feasible(*self._distances(sh, actor, foe, point), foe["speed"])

    def _feasible(self, d_a: float, d_f: float, v_f: float) -> bool:
        t_f = d_f / max(v_f, 1.0)
        if not 1.0 <= t_f <= 8.0:
            return False
        need = d_a / max(t_f + float(self.p["time_gap"]), 0.3)
        return 1.0 <= need <= self.v_max

    def _set_pair(self, lib, actor: dict, foe: dict, point) -> None:
        sh = self._shapes(lib)
        self.actor, self.target = actor["id"], foe["id"]
        self.point = point
        self.actor_lane, self.foe_lane = actor["lane"], foe["lane"]
        self.actor_stop = sh.shape(actor["lane"])[-1]
        self.foe_stop = sh.shape(foe["lane"])[-1]


class FailedYield(_JunctionEvent):
    kind = "failed_yield"

    def select(self, lib, view, t):
        family = self.ctx.family
        if family == "roundabout":
            return self._select_roundabout(lib, view, t)
        return self._select_intersection(lib, view, t)

    def _variant(self, control: str) -> str:
        v = self.p["variant"]
        if v == "auto":
            return "minor" if control == "priority" else "turn"
        return v

    def _select_intersection(self, lib, view, t):
        limit = float(self.ctx.scenario_params.get("speed_limit", 13.89))
        self.v_max = 1.2 * limit
        appr = self._approaches()
        # actors may be waiting at the stop line (they then dart out); foes must be moving
        cars = self._approaching(lib, view, appr.in_edges(), 0.0, (0.0, 70.0))
        sh = self._shapes(lib)
        # with signals a failed yield happens on green: both must have it
        cars = [
            a
            for a in cars
            if appr.control[a["junction"]] != "signal" or _signal(lib, a["id"]) in ("G", "g")
        ]
        pairs = []
        for actor in cars:
            arm, dest = actor["arm"], actor["dest"]
            control = appr.control[actor["junction"]]
            variant = self._variant(control)
            if variant == "minor" and control != "priority":
                continue  # a city's signalised junction: no main road to fail to yield to
            turn = _turn(arm, dest)
            if variant == "minor":
                if arm not in ("N", "S") or turn == "right":
                    continue
                foe_arms = ["E" if arm == "N" else "W"]  # the near lane, crossed first
                if turn == "straight":
                    foe_arms.append("W" if arm == "N" else "E")  # and the far one
                line = sh.end_line(actor["lane"])
            else:
                if turn != "left":
                    continue
                foe_arms = [OPPOSITE[arm]]
                out_lane = f"{actor['next_edge']}_{actor['lane'].rsplit('_', 1)[1]}"
                try:
                    line = sh.start_line(out_lane)
                except Exception:
                    continue
            for foe in cars:
                foe_arm = foe["arm"]
                if foe["junction"] != actor["junction"] or foe_arm not in foe_arms:
                    continue
                if foe["dest"] != OPPOSITE[foe_arm]:
                    continue
                point = _cross(*line, *sh.end_line(foe["lane"]))
                if point is None:
                    continue
                if self._can_meet(sh, actor, foe, point):
                    pairs.append((actor, foe, point))
        choice = self._pick(pairs)
        if choice is None:
            return False
        self._set_pair(lib, *choice)
        return True

    def _select_roundabout(self, lib, view, t):
        sp = self.ctx.scenario_params
        self.v_max = float(sp.get("speed_limit", 13.89))
        entries = [f"{a}_in" for a in ("E", "N", "W", "S")]
        actors = self._approaching(lib, view, entries, d_range=(8.0, 50.0))
        ring_lanes = set()
        for e in lib.edge.getIDList():
            if e.startswith("ring_"):
                for k in range(lib.edge.getLaneNumber(e)):
                    ring_lanes.add(f"{e}_{k}")
        ring = [a for a in view.on_lanes(ring_lanes, MOTOR_KINDS) if a["speed"] >= 3.0]
        sh = self._shapes(lib)
        pairs = []
        for actor in actors:
            arm = actor["edge"][:-3]
            merge_edge = actor["next_edge"]  # the ring edge leaving the entry node N<arm>
            node = lib.junction.getPosition(f"N{arm}")
            for foe in ring:
                try:
                    route = lib.vehicle.getRoute(foe["id"])
                    idx = lib.vehicle.getRouteIndex(foe["id"])
                    d_f = lib.vehicle.getDrivingDistance(foe["id"], merge_edge, 0.0)
                except Exception:
                    continue
                if merge_edge not in route[idx + 1 :] or not 0.0 < d_f < 60.0:
                    continue
                try:
                    d_a = lib.vehicle.getDrivingDistance(actor["id"], merge_edge, 0.0)
                except Exception:
                    continue
                if self._feasible(d_a, d_f, foe["speed"]):
                    pairs.append((actor, foe, (float(node[0]), float(node[1]))))
        choice = self._pick(pairs)
        if choice is None:
            return False
        actor, foe, point = choice
        self._set_pair(lib, actor, foe, point)
        self.merge_edge = actor["next_edge"]
        self.actor_stop = sh.shape(actor["lane"])[-1]
        return True

    def _route_distance(self, vid: str) -> float:
        try:
            d = self._lib.vehicle.getDrivingDistance(vid, self.merge_edge, 0.0)
        except Exception:
            d = -1e9
        if d < -1e6 or d > 1e6:  # SUMO's "unreachable": it is past the merge point
            return -1e3
        return d

    def _foe_distance(self, view):
        if self.ctx.family != "roundabout":
            return super()._foe_distance(view)
        return self._route_distance(self.target)

    def _actor_distance(self, view):
        if self.ctx.family != "roundabout":
            return super()._actor_distance(view)
        return self._route_distance(self.actor)


#: [m] to the stop line: a red-light runner is chosen within RUNNER_RANGE_M of it, its
#: foe on green within FOE_RANGE_M (about 8 s at the default 13.9 m/s, the longest time
#: to the conflict point a pair may have)
RUNNER_RANGE_M, FOE_RANGE_M = 80.0, 120.0


class RedLightRun(_JunctionEvent):
    kind = "red_light_run"
    speed_mode = 39  # ignore right of way and red lights

    def select(self, lib, view, t):
        limit = float(self.ctx.scenario_params.get("speed_limit", 13.89))
        self.v_max = 1.2 * limit
        self.time_left = self.ctx.duration - t
        edges = self._approaches().in_edges(("signal",))
        # a runner approaching the red, or one that jumps it from the stop line; foes
        # from further away, so that one standing there has the time to drive off
        cars = self._approaching(lib, view, edges, 0.0, (0.0, FOE_RANGE_M))
        sh = self._shapes(lib)
        state = {a["id"]: _signal(lib, a["id"]) for a in cars}
        pairs = []
        for actor in (a for a in cars if a["d_stop"] <= RUNNER_RANGE_M):
            if state.get(actor["id"]) not in ("r", "y", "u"):
                continue
            arm = actor["arm"]
            turn = _turn(arm, actor["dest"])
            if turn == "right":
                continue
            for foe in cars:
                foe_arm = foe["arm"]
                if state.get(foe["id"]) not in ("G", "g") or foe_arm in (arm, OPPOSITE[arm]):
                    continue
                if foe["junction"] != actor["junction"] or foe["dest"] != OPPOSITE[foe_arm]:
                    continue
                if turn == "left":
                    # a left-turner crosses only the near lane before turning
                    near = {"N": "E", "S": "W", "W": "N", "E": "S"}[arm]
                    if foe_arm != near:
                        continue
                point = _cross(*sh.end_line(actor["lane"]), *sh.end_line(foe["lane"]))
                if point is None:
                    continue
                if self._can_meet(sh, actor, foe, point):
                    pairs.append((actor, foe, point))
        choice = self._pick(pairs)
        if choice is None:
            return False
        self._set_pair(lib, *choice)
        return True

    #: [m/s] below this at the start the runner jumps the red from the stop line
    STANDING_MPS = 1.0

    def _can_meet(self, sh, actor: dict, foe: dict, point) -> bool:
        if foe["speed"] < 4.0:
            return False
        d_a, d_f = self._distances(sh, actor, foe, point)
        t_f = d_f / foe["speed"]
        if t_f + 1.0 > self.time_left:
            return False  # they would meet after the run's end
        if actor["speed"] >= self.STANDING_MPS:
            return self._feasible(d_a, d_f, foe["speed"])
        # from the stop line at full acceleration (see control): the point must be
        # reachable before the foe has passed it
        flat_out = math.sqrt(2.0 * d_a / self._lib.vehicle.getAccel(actor["id"]))
        # in time for the foe's front, or at least before its rear has passed the point
        late = foe["length"] / foe["speed"]
        return 1.0 <= t_f <= 8.0 and flat_out <= t_f + float(self.p["time_gap"]) + late

    def control(self, lib, view, t):
        if not self.jumping:
            return super().control(lib, view, t)
        # A runner standing at the line waits, then drives off at full acceleration so as
        # to reach the point with the foe: steered to the meeting time as a moving runner
        # is, it would creep across at 2 m/s
        d_a = self._actor_distance(view)
        if d_a < -1.0:
            lib.vehicle.setSpeed(self.actor, -1)
            return True
        if not self.launched:
            b = view.get(self.target)
            t_f = max(self._foe_distance(view), 0.0) / max(b["speed"], 1.0)
            flat_out = math.sqrt(2.0 * max(d_a, 0.0) / lib.vehicle.getAccel(self.actor))
            self.launched = flat_out >= t_f + float(self.p["time_gap"])
        lib.vehicle.setSpeed(self.actor, self.v_max if self.launched else 0.0)
        return False

    def begin(self, lib, view, t):
        self.jumping = view.get(self.actor)["speed"] < self.STANDING_MPS
        self.launched = False
        super().begin(lib, view, t)
        if self.jumping:
            self.notes.append("the runner stood at the line and jumps the red")
        # as SUMO gives it when the run starts, which may have moved on since the
        # selection (red, yellow or red-yellow then)
        state = _signal(lib, self.actor)
        shown = f"{_SIGNAL_LABELS.get(state, 'unknown')} ({state!r})" if state else "none ahead"
        self.notes.append(f"signal state for the actor at start: {shown} (t={t:.1f} s)")


#: speed mode of a distracted driver: SUMO's default (31) without the safe speed (bit 0)
DISTRACTED_SPEED_MODE = 30


class PedestrianEmergence(Event):
    kind = "pedestrian_emergence"
    hold = 0.0
    max_active = 20.0
    setup_timeout = 1.0

    def _crossing_for(self, lib, lane: str):
        """The crossing over the target's arm: (start on the target's right, end), lane width."""
        cache = getattr(self, "_crossings", None)
        if cache is None:
            cache = self._crossings = {}
            for e in lib.edge.getIDList():
                if (
                    e.startswith(":")
                    and "_c" in e
                    and lib.lane.getAllowed(f"{e}_0") == ("pedestrian",)
                ):
                    cache[e] = tuple(lib.lane.getShape(f"{e}_0"))
        pts = lib.lane.getShape(lane)
        (x0, y0), (x1, y1) = pts[-2], pts[-1]
        d = (x1 - x0, y1 - y0)
        best = None
        for shape in cache.values():
            (a0, b0), (a1, b1) = shape[0], shape[-1]
            p = _cross((x1, y1), d, (a0, b0), (a1 - a0, b1 - b0))
            if p is None:
                continue
            ahead = (p[0] - x1) * d[0] + (p[1] - y1) * d[1]
            dist = math.hypot(p[0] - x1, p[1] - y1)
            if ahead < 0 or dist > 15.0:
                continue
            # start on the right of the target's direction (its sidewalk side)
            right0 = d[0] * (b0 - y1) - d[1] * (a0 - x1) < 0
            start, end = ((a0, b0), (a1, b1)) if right0 else ((a1, b1), (a0, b0))
            if best is None or dist < best[0]:
                best = (dist, p, start, end)
        return best

    def select(self, lib, view, t):
        if not hasattr(self, "_road_lanes"):
            edges = Approaches(self.ctx.family, self.ctx.scenario_params).in_edges()
            self._road_lanes = {
                f"{e}_{k}"
                for e in edges
                for k in range(lib.edge.getLaneNumber(e))
                if "passenger" in lib.lane.getAllowed(f"{e}_{k}")
            }
        lanes = self._road_lanes
        walk = float(self.p["walk_speed"])
        tta = float(self.p["time_to_arrival"])
        cands = []
        for a in view.on_lanes(lanes, MOTOR_KINDS):
            if a["speed"] < 6.0:
                continue
            found = self._crossing_for(lib, a["lane"])
            if found is None:
                continue
            dist_end, p, start, end = found
            d_v = lib.lane.getLength(a["lane"]) - a["lane_pos"] + dist_end
            try:
                leader = lib.vehicle.getLeader(a["id"], d_v + 5.0)
            except Exception:
                continue
            if leader and leader[0]:
                continue
            width = lib.lane.getWidth(a["lane"])
            to_lane = max(0.0, math.hypot(p[0] - start[0], p[1] - start[1]) - 0.5 * width) + 0.8
            t_v = d_v / a["speed"]
            t_in = to_lane / walk
            if tta + t_in - 0.25 <= t_v <= tta + t_in + 0.05:
                cands.append((a, start, end, p))
        choice = None
        if cands:
            choice = cands[int(self.rng.integers(len(cands)))]
        if choice is None:
            return False
        a, start, end, p = choice
        self.target = a["id"]
        ux, uy = end[0] - start[0], end[1] - start[1]
        norm = math.hypot(ux, uy)
        self.u = (ux / norm, uy / norm)
        # from 0.8 m outside the crossing's kerb end to 3 m past its far end
        self.path0 = (start[0] - 0.8 * self.u[0], start[1] - 0.8 * self.u[1])
        self.path_len = norm + 3.8
        self.s = 0.0
        self.pid = f"event.{self.event_id}.ped"
        edge = a["lane"].rsplit("_", 1)[0]
        try:
            lib.person.add(
                self.pid,
                edge,
                lib.lane.getLength(f"{edge}_0") - 1.0,
                depart=-3,
                typeID=self._ped_type(lib),
            )
            lib.person.appendWalkingStage(self.pid, [edge], lib.lane.getLength(f"{edge}_0") - 0.5)
        except Exception as exc:
            self.notes.append(f"could not create the pedestrian: {exc}")
            return False
        self.actor = None  # the person departs with the next step
        self.crossing = p  # where the target's path meets the pedestrian's
        self.save(lib, self.target, jm=True)
        if self.p["distracted"]:
            lib.vehicle.setParameter(self.target, "junctionModel.ignoreIDs", self.pid)
        return True

    def _ped_type(self, lib) -> str:
        types = lib.vehicletype.getIDList()
        for name in ("ped", "DEFAULT_PEDTYPE"):
            if name in types:
                return name
        return "DEFAULT_PEDTYPE"

    def setup(self, lib, view, t):
        if self.pid in view:
            self.actor = self.pid
            return "start"
        return None

    def begin(self, lib, view, t):
        self.blind = bool(self.p["distracted"])
        if self.blind:
            # A pedestrian on the car's own lane is a leader to SUMO, which brakes for it
            # by its safe speed whatever junctionModel.ignoreIDs says: the distracted
            # driver keeps its speed, without that check, until past the crossing
            self.blind_speed = view.get(self.target)["speed"]
            lib.vehicle.setSpeedMode(self.target, DISTRACTED_SPEED_MODE)
        self._move(lib)
        self._drive_blind(lib, view)

    def _drive_blind(self, lib, view) -> None:
        if not self.blind:
            return
        if _ahead_of_front(view.get(self.target), self.crossing) < -2.0:  # past: it sees again
            self.blind = False
            saved = self._saved.get(self.target, {})
            lib.vehicle.setSpeedMode(self.target, saved.get("speed_mode", DEFAULT_SPEED_MODE))
            lib.vehicle.setSpeed(self.target, -1)
            return
        lib.vehicle.setSpeed(self.target, self.blind_speed)

    def _move(self, lib) -> bool:
        walk = float(self.p["walk_speed"])
        self.s += walk * self.ctx.step_length
        s = min(self.s, self.path_len)
        x = self.path0[0] + s * self.u[0]
        y = self.path0[1] + s * self.u[1]
        angle = (90.0 - math.degrees(math.atan2(self.u[1], self.u[0]))) % 360.0
        lib.person.moveToXY(self.pid, "", x, y, angle, 6)
        done = self.s >= self.path_len
        self.velocity = {} if done else {self.pid: (walk * self.u[0], walk * self.u[1])}
        return done

    def control(self, lib, view, t):
        done = self._move(lib)
        if self.target in view:
            self._drive_blind(lib, view)
        return done

    def cleanup(self, lib) -> None:
        pid = getattr(self, "pid", None)
        if pid is not None:
            try:
                if pid in lib.person.getIDList():
                    lib.person.remove(pid)
            except Exception:
                pass


__all__ = ["FailedYield", "PedestrianEmergence", "RedLightRun", "np"]
