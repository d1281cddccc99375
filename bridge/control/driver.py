"""Apply external commands to the SUMO session between two steps.

A vehicle taken over (or added) gets speed mode 0 and lane-change mode 0: SUMO's own
safety checks and lane choices are off for it, because the external stack is the
driver and the stored trajectory must be the commanded one (a speed command is the
speed after the step, a pose the position). Its former modes come back on
``release``. The session's ``controlled`` set marks these agents in every Frame.

One pass over the commands of the step, never over all agents: the commands are few.
"""

from __future__ import annotations

import math

from bridge.control.commands import Command, ControlError

# SUMO vehicle classes of the kinds an external vehicle may have
_VCLASS = {"car": "passenger", "truck": "truck", "bus": "bus", "motorcycle": "motorcycle",
           "bicycle": "bicycle"}  # fmt: skip
#: [s] how long a lane-change command stays in force
LANE_CHANGE_HOLD_S = 10.0
#: [m] a pose farther than this from the nearest lane's centre line is off the network
OFF_NETWORK_M = 10.0


class ExternalDriver:
    """The agents driven from outside, and the commands applied to them."""

    def __init__(self) -> None:
        self.modes: dict[str, tuple[int, int]] = {}  # agent -> its (speed, lane-change) modes
        self.pending: set[str] = set()  # added, not yet in the simulation (next step)
        self._types: dict[str, str] = {}  # kind -> the vType made for external vehicles
        self.applied = 0

    def apply(self, session, commands: list[Command], refused=None) -> None:
        """Carry out ``commands`` before the next step. One the run cannot follow raises
        ControlError (the earlier ones of the list are applied), or, given ``refused``,
        goes to ``refused(command, error)`` and the others are carried out. A command is
        checked before it changes its vehicle, so a refused one leaves it as it was."""
        if not commands and not session.controlled:
            return  # the usual lock-step answer: nothing to do, not even a look at SUMO
        sumo = session.sumo
        present = set(sumo.vehicle.getIDList())
        self.pending -= present
        known = present | self.pending
        for gone in [a for a in session.controlled if a not in known]:
            session.controlled.discard(gone)  # arrived or removed: nothing left to drive
            self.modes.pop(gone, None)
        for command in commands:
            try:
                self._follow(session, sumo, command, present)
            except ControlError as exc:
                if refused is None:
                    raise
                refused(command, exc)
                continue
            self.applied += 1

    def _follow(self, session, sumo, command: Command, present: set[str]) -> None:
        try:
            self._apply_one(session, sumo, command, present)
        except ControlError:
            raise
        except Exception as exc:  # libsumo's TraCIException: SUMO's own refusal
            text = " ".join(str(exc).split())[:200]
            raise ControlError(
                f"command for {command.agent_id!r}: SUMO refused it ({text})"
            ) from None

    def _apply_one(self, session, sumo, c: Command, present: set[str]) -> None:
        vid = c.agent_id
        if c.add:
            if vid in present or vid in self.pending:
                raise ControlError(f"add {vid!r}: an agent of that id exists already")
            self._add(sumo, c)
            session.controlled.add(vid)
        elif vid not in present and vid not in self.pending:
            raise ControlError(
                f"command for unknown agent {vid!r} (no SUMO vehicle of that id now; "
                "persons cannot be driven)"
            )
        elif c.release:
            self._release(session, sumo, vid)
            return
        else:
            # the checks first: a refused command must not leave its vehicle taken over
            if c.has_pose:  # against the lanes of the vehicle's own class, as moveToXY maps it
                self._check_on_network(sumo, c, sumo.vehicle.getVehicleClass(vid))
            if c.lane_change is not None:
                target = self._lane_target(sumo, vid, c.lane_change)
            if vid not in session.controlled:
                self.modes[vid] = (
                    sumo.vehicle.getSpeedMode(vid),
                    sumo.vehicle.getLaneChangeMode(vid),
                )
                sumo.vehicle.setSpeedMode(vid, 0)
                sumo.vehicle.setLaneChangeMode(vid, 0)
                session.controlled.add(vid)
        if c.has_pose:
            self._pose(sumo, c)
        elif c.speed is not None:
            sumo.vehicle.setSpeed(vid, c.speed)
        if c.accel is not None:
            dt = sumo.simulation.getDeltaT()
            sumo.vehicle.setSpeed(vid, max(0.0, sumo.vehicle.getSpeed(vid) + c.accel * dt))
        if c.lane_change is not None:  # an added vehicle has a pose, so no lane change
            # held long enough for the change to finish: with the sublane model SUMO moves
            # the vehicle across at its lateral speed, over several steps
            sumo.vehicle.changeLane(vid, target, LANE_CHANGE_HOLD_S)

    def _add(self, sumo, c: Command) -> None:
        type_id = self._types.get(c.kind)
        if type_id is None:
            type_id = f"risknet_external_{c.kind}"
            sumo.vehicletype.copy("DEFAULT_VEHTYPE", type_id)
            sumo.vehicletype.setVehicleClass(type_id, _VCLASS[c.kind])
            self._types[c.kind] = type_id
        self._check_on_network(sumo, c, _VCLASS[c.kind])
        # no route: SUMO puts it on some edge, and the pose below moves it at once
        sumo.vehicle.add(c.agent_id, routeID="", typeID=type_id)
        if c.length is not None:
            sumo.vehicle.setLength(c.agent_id, c.length)
        if c.width is not None:
            sumo.vehicle.setWidth(c.agent_id, c.width)
        sumo.vehicle.setSpeedMode(c.agent_id, 0)
        sumo.vehicle.setLaneChangeMode(c.agent_id, 0)
        self.modes[c.agent_id] = (31, 1621)  # SUMO's defaults, for a release
        self.pending.add(c.agent_id)

    @staticmethod
    def _check_on_network(sumo, c: Command, vclass: str) -> None:
        try:
            edge, pos, lane = sumo.simulation.convertRoad(c.x, c.y, False, vclass)
        except Exception:  # libsumo's TraCIException: no road for that position at all
            edge = ""
        if edge:
            nx, ny = sumo.simulation.convert2D(edge, pos, lane)
            if math.hypot(nx - c.x, ny - c.y) <= OFF_NETWORK_M:
                return
        raise ControlError(
            f"pose of {c.agent_id!r} at ({c.x:g}, {c.y:g}) is off the network "
            f"(more than {OFF_NETWORK_M:g} m from any lane)"
        )

    @staticmethod
    def _pose(sumo, c: Command) -> None:
        # our pose is the box centre; SUMO places the front bumper, angle from north, clockwise.
        # The vehicle's own length (an added one: set from the command), which is the one
        # the run reads back at departure to find the centre again.
        half = 0.5 * sumo.vehicle.getLength(c.agent_id)
        front_x = c.x + half * math.cos(c.heading)
        front_y = c.y + half * math.sin(c.heading)
        angle = (90.0 - math.degrees(c.heading)) % 360.0
        sumo.vehicle.moveToXY(c.agent_id, "", -1, front_x, front_y, angle, keepRoute=2)
        if c.speed is not None:
            sumo.vehicle.setSpeed(c.agent_id, c.speed)

    @staticmethod
    def _lane_target(sumo, vid: str, direction: str) -> int:
        index = sumo.vehicle.getLaneIndex(vid)
        lanes = sumo.edge.getLaneNumber(sumo.vehicle.getRoadID(vid))
        target = index + (1 if direction == "left" else -1)  # SUMO counts lanes from the right
        if not 0 <= target < lanes:
            raise ControlError(f"lane change {direction} for {vid!r}: no lane there")
        return target

    def _release(self, session, sumo, vid: str) -> None:
        if vid not in session.controlled:
            raise ControlError(f"release {vid!r}: it is not controlled")
        speed_mode, lane_mode = self.modes.pop(vid, (31, 1621))
        sumo.vehicle.setSpeed(vid, -1)  # SUMO's car-following again
        sumo.vehicle.setSpeedMode(vid, speed_mode)
        sumo.vehicle.setLaneChangeMode(vid, lane_mode)
        session.controlled.discard(vid)
        self.pending.discard(vid)
