"""Highway injectors: cut_in, side_merge, rear_cut_in, blocked_lane_change, hard_brake.

Conventions: the carriageways are edges ``eb`` and ``wb`` with lanes
``<edge>_<k>`` (k = 0 is the rightmost). Along one edge ``lane_pos`` is the
front bumper's distance from the edge start on every lane, so ``lane_pos``
is the front and ``lane_pos - length`` the rear of a vehicle. Pairs are
chosen at least 150 m after the edge start and 500 m before its end, so a
manoeuvre finishes on the road.

Forced lane changes use lane-change mode 0 (no own changes; a TraCI request
is carried out without regard to others) and ``changeLane`` with the
sublane model's lateral speed (``setMaxSpeedLat``). The ego keeps its lane
(mode 0) while the event runs: it reacts by braking only, as most drivers
in highD do.
"""

from __future__ import annotations

from bridge.events.base import DEFAULT_SPEED_MODE, Event, View
from risknet.frame import AgentKind

EDGES = ("eb", "wb")
MARGIN_START = 150.0  # [m] from the edge start
MARGIN_END = 500.0  # [m] before the edge end
CAR = (int(AgentKind.CAR),)
ROAD = (int(AgentKind.CAR), int(AgentKind.TRUCK), int(AgentKind.BUS))


def _split(lane: str) -> tuple[str, int] | None:
    edge, _, idx = lane.rpartition("_")
    if edge not in EDGES or not idx.isdigit():
        return None
    return edge, int(idx)


def force_lane_change(lib, vid: str, lane_index: int, lateral_speed: float) -> None:
    """Move ``vid`` sideways onto the centre of lane ``lane_index`` of its edge at
    ``lateral_speed`` (sublane model: ``changeSublane`` by the exact lateral distance)."""
    lane = lib.vehicle.getLaneID(vid)
    edge, _, idx = lane.rpartition("_")
    here = int(idx)
    # lateral distance from the vehicle's position to the target lane's centre line
    dist = -lib.vehicle.getLateralLanePosition(vid)
    step = 1 if lane_index > here else -1
    for k in range(here, lane_index, step):
        a, b = lib.lane.getWidth(f"{edge}_{k}"), lib.lane.getWidth(f"{edge}_{k + step}")
        dist += step * 0.5 * (a + b)
    lib.vehicle.setMaxSpeedLat(vid, lateral_speed)
    lib.vehicle.changeSublane(vid, dist)


def _front(a: dict) -> float:
    return a["lane_pos"]


def _rear(a: dict) -> float:
    return a["lane_pos"] - a["length"]


class _HighwayEvent(Event):
    def _lanes(self) -> int:
        return int(self.ctx.scenario_params.get("lanes", 3))

    def _edge_len(self, lib, edge: str) -> float:
        return lib.lane.getLength(f"{edge}_0")

    def _candidates(self, lib, view: View, kinds=ROAD, min_speed: float = 18.0) -> list[dict]:
        out = []
        lanes = {f"{e}_{k}" for e in EDGES for k in range(self._lanes())}
        for a in view.on_lanes(lanes, kinds):
            edge, _ = _split(a["lane"])
            if a["speed"] < min_speed:
                continue
            if not MARGIN_START <= a["lane_pos"] <= self._edge_len(lib, edge) - MARGIN_END:
                continue
            out.append(a)
        return out

    def _lane_index(self, a: dict) -> int:
        return _split(a["lane"])[1]

    def restore(self, lib) -> None:
        present = set(lib.vehicle.getIDList())
        for vid, saved in self._saved.items():
            if vid not in present:
                continue
            if saved.get("action_step") is not None:
                lib.vehicle.setActionStepLength(vid, saved["action_step"], True)
            if saved.get("speed_factor") is not None:
                lib.vehicle.setSpeedFactor(vid, saved["speed_factor"])
        super().restore(lib)

    def _lateral_offset(self, lib, vid: str) -> float:
        try:
            return abs(lib.vehicle.getLateralLanePosition(vid))
        except Exception:
            return 0.0

    def _leader_gap(self, lib, vid: str, dist: float = 150.0) -> float:
        try:
            leader = lib.vehicle.getLeader(vid, dist)
        except Exception:
            return 0.0
        if not leader or not leader[0]:
            return float("inf")
        return float(leader[1])

    def _in_lane(self, lib, view: View, vid: str, lane_index: int) -> bool:
        a = view.get(vid)
        if a is None or _split(a["lane"]) is None:
            return False
        return self._lane_index(a) == lane_index and self._lateral_offset(lib, vid) < 0.3


def _set_reaction(self_, lib, vid: str) -> None:
    """Give ``vid`` the event's reaction time (its action step length), remembering the old."""
    if "reaction_time" not in self_.p:
        return
    self_.save(lib, vid)
    self_._saved[vid].setdefault("action_step", lib.vehicle.getActionStepLength(vid))
    lib.vehicle.setActionStepLength(vid, float(self_.p["reaction_time"]), True)


class _PositionedLaneChange(_HighwayEvent):
    """Shared mechanics: bring the actor to ``actor_rear = ego_front + offset``, then change."""

    offset_tolerance = 1.0  # [m]

    def _offset(self) -> float:
        return float(self.p["gap"])

    def _error(self, ego: dict, actor: dict) -> float:
        return _front(ego) + self._offset() - _rear(actor)

    def setup(self, lib, view, t):
        ego, actor = view.get(self.target), view.get(self.actor)
        err = self._error(ego, actor)
        if abs(err) <= self.offset_tolerance and abs(actor["speed"] - ego["speed"]) < 2.0:
            return "start"
        v = ego["speed"] + max(-6.0, min(6.0, 0.8 * err))
        lib.vehicle.setSpeed(self.actor, max(0.0, v))
        return None

    def _prepare(self, lib) -> None:
        for vid in (self.actor, self.target):
            self.save(lib, vid)
            lib.vehicle.setLaneChangeMode(vid, 0)

    def _engage(self, lib, pairs: list, lane_shift: int = 0) -> bool:
        """Pick one (ego, actor) pair, take both over, aim at the ego's lane plus ``lane_shift``."""
        choice = self._pick(pairs)
        if choice is None:
            return False
        ego, actor = choice
        self.target, self.actor = ego["id"], actor["id"]
        self.lane_index = self._lane_index(ego) + lane_shift
        self._prepare(lib)
        return True

    def _change(self, lib, lane_index: int, vid: str | None = None) -> None:
        force_lane_change(lib, vid or self.actor, lane_index, float(self.p["lateral_speed"]))


#: [m/s] a cut-in ego slower than its speed when chosen by this gave up free flow (a
#: jam ahead): the attempt is dropped, as a cut-in in front of a queue is none
EGO_SLOWED_MPS = 3.0


class CutIn(_PositionedLaneChange):
    """The cutting car changes lanes ``gap`` metres in front of the ego while already
    ``speed_diff`` slower. Setup holds the ego at its free-flow speed (an actor slowing on
    its left would otherwise brake it too, by SUMO's rule against overtaking on the
    right), brings the actor ``lead`` metres beyond the spot at the ego's speed, then
    lets it fall back at ``speed_diff`` below the ego until the gap has closed to
    ``gap``: both hold when the change starts."""

    kind = "cut_in"
    setup_timeout = 20.0  # [s] ahead of the spot, then back to it

    def _lead(self, lib, vid: str) -> float:
        """[m] beyond the spot, so that slowing by speed_diff (at the actor's deceleration)
        and one more second at the difference end at the spot."""
        dv = float(self.p["speed_diff"])
        return dv * (0.5 * dv / lib.vehicle.getDecel(vid) + 1.0)

    def setup(self, lib, view, t):
        ego, actor = view.get(self.target), view.get(self.actor)
        if self.held_speed is None:
            self.held_speed = ego["speed"]
            # an ego driven from outside (bridge.control: its own speed mode) is left alone
            self.hold_ego = lib.vehicle.getSpeedMode(self.target) == DEFAULT_SPEED_MODE
        if self.hold_ego:
            lib.vehicle.setSpeed(self.target, self.held_speed)  # still within safe speeds
        if ego["speed"] < self.held_speed - EGO_SLOWED_MPS:
            return ("abort", f"the ego was slowed by traffic ahead ({ego['speed']:.1f} m/s)")
        dv = float(self.p["speed_diff"])
        err = self._error(ego, actor)  # > 0: the actor's rear is behind the spot
        if self.falling_back:
            if err >= 0.0 and ego["accel"] >= -1.0:
                return "start"
            if err > self.offset_tolerance:  # overshot while the ego braked: again
                self.falling_back = False
            else:
                lib.vehicle.setSpeed(self.actor, max(0.0, ego["speed"] - dv))
                return None
        to_gain = err + self._lead(lib, self.actor)  # > 0: it must gain on the ego
        if abs(to_gain) <= self.offset_tolerance and abs(actor["speed"] - ego["speed"]) < 1.0:
            self.falling_back = True
            lib.vehicle.setSpeed(self.actor, max(0.0, ego["speed"] - dv))
            return None
        v = ego["speed"] + max(-6.0, min(6.0, 0.8 * to_gain))
        lib.vehicle.setSpeed(self.actor, max(0.0, v))
        return None

    def select(self, lib, view, t):
        self.held_speed, self.falling_back, self.hold_ego = None, False, False  # per attempt
        cands = self._candidates(lib, view)
        by_lane: dict[str, list[dict]] = {}
        for a in cands:
            by_lane.setdefault(a["lane"], []).append(a)
        gap = float(self.p["gap"])
        pairs = []
        wanted = self.p.get("target") or None
        for ego in cands:
            if wanted is not None and ego["id"] != wanted:
                continue
            edge, k = _split(ego["lane"])
            if ego["speed"] < 20.0 or ego["accel"] < -1.0:
                continue  # free flow: not in a braking wave
            # the spot in front of the ego must be free, and stay so while the ego is
            # held at its speed: its leader 2 s beyond it
            if self._leader_gap(lib, ego["id"]) < gap + 25.0 + 2.0 * ego["speed"]:
                continue
            for side in (k - 1, k + 1):
                for actor in by_lane.get(f"{edge}_{side}", []):
                    if actor["kind"] != int(AgentKind.CAR):
                        continue
                    to_gain = self._error(ego, actor) + self._lead(lib, actor["id"])
                    if abs(to_gain) > 40.0 or self._leader_gap(lib, actor["id"]) < to_gain + 15:
                        continue
                    if to_gain > 0 and lib.vehicle.getAllowedSpeed(actor["id"]) < ego["speed"] + 1:
                        continue  # it must gain on the ego, and its speed limit forbids it
                    pairs.append((ego, actor))
        return self._engage(lib, pairs)

    def begin(self, lib, view, t):
        ego = view.get(self.target)
        self.speed = max(0.0, ego["speed"] - float(self.p["speed_diff"]))
        if self.hold_ego:
            lib.vehicle.setSpeed(self.target, -1)  # from here the ego drives itself
        _set_reaction(self, lib, self.target)
        self._change(lib, self.lane_index)
        lib.vehicle.setSpeed(self.actor, self.speed)

    def control(self, lib, view, t):
        # slower than the ego by speed_diff until the actor is in the lane, then hold
        done = self._in_lane(lib, view, self.actor, self.lane_index)
        if not done:
            self.speed = max(0.0, view.get(self.target)["speed"] - float(self.p["speed_diff"]))
        lib.vehicle.setSpeed(self.actor, self.speed)
        return done


class SideMerge(_PositionedLaneChange):
    kind = "side_merge"
    setup_timeout = 30.0

    def select(self, lib, view, t):
        cands = self._candidates(lib, view)
        pairs = []
        for ego in cands:
            if ego["kind"] != int(AgentKind.TRUCK):
                continue
            edge, k = _split(ego["lane"])
            if k < 1:
                continue
            for actor in cands:
                if actor["kind"] != int(AgentKind.CAR) or actor["lane"] != f"{edge}_{k - 1}":
                    continue
                err = self._error(ego, actor)
                # the car comes from behind or is alongside: it has to accelerate
                if 0.0 <= err <= 100.0 and self._leader_gap(lib, actor["id"]) >= err + 15.0:
                    pairs.append((ego, actor))
        self.truck_moves = False
        if not pairs and self._lanes() >= 2:
            # none in a left lane: a truck in the rightmost lane with a car behind it first
            # moves one lane left (as if to overtake), then the car comes up on its right
            for ego in cands:
                edge, k = _split(ego["lane"])
                if ego["kind"] != int(AgentKind.TRUCK) or k != 0:
                    continue
                if not self._left_lane_free(lib, view, ego, cands):
                    continue
                for actor in cands:
                    if actor["kind"] != int(AgentKind.CAR) or actor["lane"] != ego["lane"]:
                        continue
                    err = self._error(ego, actor)
                    if ego["length"] + 10.0 <= err <= 100.0:
                        pairs.append((ego, actor))
            self.truck_moves = bool(pairs)
        if not self._engage(lib, pairs, lane_shift=1 if self.truck_moves else 0):
            return False
        if self.truck_moves:
            force_lane_change(lib, self.target, self.lane_index, 0.6)
        return True

    def _left_lane_free(self, lib, view, ego, cands) -> bool:
        edge, k = _split(ego["lane"])
        for other in cands:
            if other["lane"] != f"{edge}_{k + 1}":
                continue
            if _rear(ego) - 40.0 <= _front(other) and _rear(other) <= _front(ego) + 30.0:
                return False
        return True

    def setup(self, lib, view, t):
        ego, actor = view.get(self.target), view.get(self.actor)
        if self.truck_moves:
            if not self._in_lane(lib, view, self.target, self.lane_index):
                return None
            self.truck_moves = False
            self.notes.append(f"the truck moved one lane left first (t={t:.1f} s)")
        err = self._error(ego, actor)
        if err <= self.offset_tolerance:
            return "start"
        # accelerate past the truck: never slower than it
        v = ego["speed"] + max(2.0, min(8.0, 0.8 * err))
        lib.vehicle.setSpeed(self.actor, v)
        return None

    def begin(self, lib, view, t):
        ego = view.get(self.target)
        self.speed = ego["speed"] + float(self.p["speed_gain"])
        self._change(lib, self.lane_index)
        lib.vehicle.setSpeed(self.actor, self.speed)

    def control(self, lib, view, t):
        lib.vehicle.setSpeed(self.actor, self.speed)
        return self._in_lane(lib, view, self.actor, self.lane_index)


#: [m/s] how far below ego + speed_diff a rear cut-in's overtaker may be held by its limit
OVERTAKE_SLACK_MPS = 0.5


class RearCutIn(_PositionedLaneChange):
    kind = "rear_cut_in"
    setup_timeout = 20.0

    def select(self, lib, view, t):
        cands = self._candidates(lib, view)
        gap = float(self.p["gap"])
        pairs = []
        for ego in cands:
            edge, k = _split(ego["lane"])
            if k + 1 >= self._lanes():
                continue
            if self._leader_gap(lib, ego["id"]) < gap + 30.0:
                continue
            for actor in cands:
                if actor["kind"] != int(AgentKind.CAR) or actor["lane"] != f"{edge}_{k + 1}":
                    continue
                behind = _rear(ego) - _front(actor)
                need = self._error(ego, actor) + 20.0  # the actor's way past the ego
                if not (5.0 <= behind <= 60.0 and self._leader_gap(lib, actor["id"]) >= need):
                    continue
                # its speed limit must let it overtake at speed_diff, or it passes slower
                faster = ego["speed"] + float(self.p["speed_diff"])
                if lib.vehicle.getAllowedSpeed(actor["id"]) >= faster - OVERTAKE_SLACK_MPS:
                    pairs.append((ego, actor))
        return self._engage(lib, pairs)

    def setup(self, lib, view, t):
        ego, actor = view.get(self.target), view.get(self.actor)
        if self._error(ego, actor) <= 0.0:
            return "start"
        lib.vehicle.setSpeed(self.actor, ego["speed"] + float(self.p["speed_diff"]))
        return None

    def begin(self, lib, view, t):
        ego, actor = view.get(self.target), view.get(self.actor)
        self.speed = max(0.0, ego["speed"] - float(self.p["brake"]))
        _set_reaction(self, lib, self.target)
        self._change(lib, self.lane_index)
        # slow down while cutting in, at brake_decel (speed mode 27: no max-decel limit)
        self.brake_time = max(0.1, (actor["speed"] - self.speed) / float(self.p["brake_decel"]))
        lib.vehicle.setSpeedMode(self.actor, 27)
        lib.vehicle.slowDown(self.actor, self.speed, self.brake_time)

    def control(self, lib, view, t):
        if t - self.start_time >= self.brake_time:
            lib.vehicle.setSpeed(self.actor, self.speed)
        return t - self.start_time >= self.brake_time and self._in_lane(
            lib, view, self.actor, self.lane_index
        )


CLOSERS = 2  # the paper's Scenario 1: two vehicles close in behind the ego
CLOSE_BEHIND_M = 25.0  # [m] from the ego's rear: the nearest closer when the ego changes
CLOSER_RANGE_M = 150.0  # [m] from the ego's rear to a closer's front


def _closers(cands: list[dict], ego: dict) -> list[str]:
    """The ids of the (at most ``CLOSERS``) nearest vehicles behind ``ego`` in its lane
    within ``CLOSER_RANGE_M``, nearest first."""
    behind = sorted(
        (a for a in cands if a["lane"] == ego["lane"] and _front(a) < _rear(ego)),
        key=lambda a: _rear(ego) - _front(a),
    )
    return [a["id"] for a in behind[:CLOSERS] if _rear(ego) - _front(a) < CLOSER_RANGE_M]


class BlockedLaneChange(_HighwayEvent):
    kind = "blocked_lane_change"
    setup_timeout = 20.0

    def select(self, lib, view, t):
        cands = self._candidates(lib, view)
        gap = float(self.p["gap"])
        pairs = []
        for ego in cands:
            if ego["kind"] != int(AgentKind.CAR):
                continue
            edge, k = _split(ego["lane"])
            if k < 1:
                continue
            # every vehicle behind it in its lane, candidate or not: one left out (slow,
            # near the edge's end) would sit between the closers and the ego
            closers = _closers(list(view.on_lanes({ego["lane"]}, ROAD)), ego)
            for slow in cands:
                if slow["lane"] != f"{edge}_{k - 1}":
                    continue
                ahead = _rear(slow) - _front(ego)
                if gap <= ahead <= gap + 60.0:
                    pairs.append(
                        (ego, slow, closers, self._closes_in_time(view, ego, ahead, closers))
                    )
        # the scenario wants two closers, near the ego when it changes lanes: the pairs
        # with the most of them, those whose nearest can close in by then first (often
        # fewer than two in light traffic; the notes say how many it had)
        most = max((len(closers) for _, _, closers, _ in pairs), default=0)
        best = [pair for pair in pairs if len(pair[2]) == most]
        choice = self._pick([pair for pair in best if pair[3]] or best)
        if choice is None:
            return False
        ego, slow, self.others, in_time = choice
        if most and not in_time:
            self.notes.append(
                f"the nearest vehicle behind the ego could not be within {CLOSE_BEHIND_M:g} m "
                f"of it when it changed lanes (t={t:.1f} s)"
            )
        if most < CLOSERS:
            self.notes.append(
                f"{most} of the {CLOSERS} vehicles behind the ego to close in: no other "
                f"within {CLOSER_RANGE_M:g} m behind it in its lane at t={t:.1f} s"
            )
        self.actor, self.target = ego["id"], slow["id"]
        self.lane_index = self._lane_index(ego) - 1
        edge = _split(ego["lane"])[0]
        self.v_ego = ego["speed"]
        self.v_slow = max(0.0, ego["speed"] - float(self.p["slow_diff"]))
        for vid in (self.actor, self.target, *self.others):
            self.save(lib, vid)
            lib.vehicle.setLaneChangeMode(vid, 0)
        # the ego keeps its speed; the slow vehicle slows; the two behind close in
        lib.vehicle.setSpeed(self.actor, self.v_ego)
        lib.vehicle.slowDown(self.target, self.v_slow, 2.0)
        closing = self.v_ego + float(self.p["closing_diff"])
        for vid in self.others:
            # past its own limit (lane limit x speed factor) setSpeed is capped there:
            # the closer gets the speed factor the closing speed needs, given back after
            factor = lib.vehicle.getSpeedFactor(vid)
            limit = lib.vehicle.getAllowedSpeed(vid) / factor
            if closing > factor * limit:
                self._saved[vid].setdefault("speed_factor", factor)  # given back in restore
                lib.vehicle.setSpeedFactor(vid, 1.01 * closing / limit)
            lib.vehicle.setSpeed(vid, closing)
        self.edge = edge
        return True

    def _closes_in_time(self, view, ego: dict, ahead: float, closers: list[str]) -> bool:
        """Whether the nearest closer, at closing_diff faster than the ego, can be within
        CLOSE_BEHIND_M of it by the time the gap to the slow vehicle has shrunk to ``gap``."""
        if not closers:
            return False
        behind = _rear(ego) - _front(view.get(closers[0]))
        until_change = (ahead - float(self.p["gap"])) / max(float(self.p["slow_diff"]), 1.0)
        return max(0.0, behind - CLOSE_BEHIND_M) / float(self.p["closing_diff"]) <= until_change

    def setup(self, lib, view, t):
        ego, slow = view.get(self.actor), view.get(self.target)
        if slow["speed"] <= self.v_slow + 0.5:
            lib.vehicle.setSpeed(self.target, self.v_slow)
        if _rear(slow) - _front(ego) <= float(self.p["gap"]):
            return "start"
        return None

    def begin(self, lib, view, t):
        lib.vehicle.setSpeed(self.target, self.v_slow)
        force_lane_change(lib, self.actor, self.lane_index, float(self.p["lateral_speed"]))
        # from here the ego's own car-following decides its speed (it brakes for the slow one)
        lib.vehicle.setSpeed(self.actor, -1)

    def control(self, lib, view, t):
        lib.vehicle.setSpeed(self.target, self.v_slow)
        return self._in_lane(lib, view, self.actor, self.lane_index)


class HardBrake(_HighwayEvent):
    kind = "hard_brake"
    hold = 4.0

    def select(self, lib, view, t):
        cands = self._candidates(lib, view)
        by_lane: dict[str, list[dict]] = {}
        for a in cands:
            by_lane.setdefault(a["lane"], []).append(a)
        to_speed = float(self.p["to_speed"])
        pairs = []
        for group in by_lane.values():
            group = sorted(group, key=_front)
            for follower, leader in zip(group, group[1:], strict=False):
                gap = _rear(leader) - _front(follower)
                if not 2.0 <= gap <= 50.0 or leader["speed"] < to_speed + 5.0:
                    continue
                if gap / max(follower["speed"], 0.1) <= float(self.p["max_headway"]):
                    pairs.append((leader, follower))
        choice = self._pick(pairs)
        if choice is None:
            return False
        leader, follower = choice
        self.actor, self.target = leader["id"], follower["id"]
        for vid in (self.actor, self.target):
            self.save(lib, vid)
            lib.vehicle.setLaneChangeMode(vid, 0)
        return True

    def begin(self, lib, view, t):
        # the follower reacts with a delay: SUMO revises its decisions once per action step
        _set_reaction(self, lib, self.target)
        leader = view.get(self.actor)
        to_speed = float(self.p["to_speed"])
        self.brake_time = max(0.1, (leader["speed"] - to_speed) / float(self.p["decel"]))
        # speed mode 27: safe speed, max accel, right of way, red lights; no max-decel limit
        lib.vehicle.setSpeedMode(self.actor, 27)
        lib.vehicle.slowDown(self.actor, to_speed, self.brake_time)

    def control(self, lib, view, t):
        if t - self.start_time < self.brake_time:
            return False
        lib.vehicle.setSpeed(self.actor, float(self.p["to_speed"]))
        return t - self.start_time >= self.brake_time + 2.0
