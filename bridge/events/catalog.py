"""The event catalogue: kinds, their parameters, the families they fit, and parsing.

An event is written on the command line as ``KIND[:param=value,...]``, e.g.
``cut_in:gap=4,lateral_speed=2.5``. :func:`resolve_events` checks every
event against the scenario family and its resolved parameters and returns
:class:`EventSpec` objects with every parameter filled in, so a bad event is
refused before anything is built or written.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

from sumo_scenarios import ParamSpec, ScenarioError


class EventError(ValueError):
    """A user error in an event specification (one line)."""


def _at(default: float = 5.0) -> ParamSpec:
    return ParamSpec(
        "at",
        float,
        default,
        "earliest trigger time (s); the event fires the first time after it that a "
        "suitable actor/target pair exists",
        minimum=0.0,
        maximum=86400.0,
    )


def _lateral(default: float) -> ParamSpec:
    return ParamSpec(
        "lateral_speed",
        float,
        default,
        "lateral speed of the forced lane change (m/s)",
        minimum=0.3,
        maximum=4.0,
    )


def _reaction(default: float, who: str) -> ParamSpec:
    return ParamSpec(
        "reaction_time",
        float,
        default,
        f"reaction time of {who} during the event (s): its SUMO action step length, how "
        "often it revises its speed (0.1 = every step, SUMO's default)",
        minimum=0.1,
        maximum=2.5,
    )


@dataclass(frozen=True)
class EventKind:
    name: str
    description: str
    families: tuple[str, ...]
    params: tuple[ParamSpec, ...]
    #: extra fit check against the resolved scenario parameters: returns a reason or None
    fits: Callable[[str, Mapping[str, object]], str | None] = field(
        default=lambda family, params: None, repr=False, compare=False
    )
    #: what ``actor`` and ``target`` mean for this kind
    roles: str = ""

    def param(self, name: str) -> ParamSpec:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)


def _signal_only(family: str, params: Mapping[str, object]) -> str | None:
    if family == "city":
        if _city_controls(params).count("signal") == 0:
            return "needs signalised junctions (--param signal_share above 0); this city has none"
        return None
    if params.get("control") != "signal":
        return (
            f"needs a signalised intersection (--param control=signal); "
            f"this one has control={params.get('control')}"
        )
    return None


def _city_controls(params: Mapping[str, object]) -> list[str]:
    from sumo_scenarios.city import layout

    return list(layout(params).values())


def _crossings(family: str, params: Mapping[str, object]) -> str | None:
    if family != "city":
        return None
    if not params.get("pedestrians"):
        return "needs sidewalks and crossings (--param pedestrians=true)"
    if all(c == "roundabout" for c in _city_controls(params)):
        return "needs a junction with crossings; every junction of this city is a roundabout"
    return None


KINDS: dict[str, EventKind] = {}


def _register(kind: EventKind) -> None:
    KINDS[kind.name] = kind


_register(
    EventKind(
        "cut_in",
        "a vehicle in the adjacent lane is placed alongside a chosen ego, then changes into "
        "a gap in front of it that is smaller than it would accept, slower than the ego",
        ("highway",),
        (
            _at(),
            ParamSpec(
                "gap",
                float,
                5.0,
                "bumper gap from the ego's front to the actor's rear when the lane change "
                "starts (m)",
                minimum=1.0,
                maximum=40.0,
            ),
            ParamSpec(
                "speed_diff",
                float,
                4.0,
                "the actor's speed below the ego's during the cut-in (m/s)",
                minimum=0.0,
                maximum=10.0,
            ),
            _lateral(2.0),
            _reaction(1.0, "the ego"),
            # an externally driven ego (risknet run --controller) is named here, so
            # that the cut-in tests that controller
            ParamSpec(
                "target",
                str,
                "",
                "the ego's vehicle id (empty: any suitable vehicle)",
            ),
        ),
        roles="actor: the cutting-in vehicle; target: the ego it cuts in front of",
    )
)
_register(
    EventKind(
        "side_merge",
        "paper Scenario 2: a truck ego cruises in its lane; a car on its right accelerates "
        "alongside and merges into the truck's lane",
        ("highway",),
        (
            _at(),
            ParamSpec(
                "gap",
                float,
                -6.0,
                "longitudinal offset of the car's rear ahead of the truck's front when the "
                "merge starts (m); negative = still alongside",
                minimum=-10.0,
                maximum=20.0,
            ),
            ParamSpec(
                "speed_gain",
                float,
                2.0,
                "the car's speed above the truck's while merging (m/s)",
                minimum=0.0,
                maximum=10.0,
            ),
            _lateral(1.5),
        ),
        roles="actor: the merging car; target: the truck ego",
    )
)
_register(
    EventKind(
        "rear_cut_in",
        "paper Scenario 3: a faster vehicle approaches from behind in the left lane, "
        "overtakes the ego, cuts in in front of it and slows down",
        ("highway",),
        (
            _at(),
            ParamSpec(
                "speed_diff",
                float,
                6.0,
                "the actor's speed above the ego's while overtaking (m/s)",
                minimum=1.0,
                maximum=15.0,
            ),
            ParamSpec(
                "gap",
                float,
                3.0,
                "bumper gap from the ego's front to the actor's rear when the cut-in starts (m)",
                minimum=1.0,
                maximum=40.0,
            ),
            ParamSpec(
                "brake",
                float,
                5.0,
                "as it cuts in, the actor slows to the ego's speed minus this (m/s)",
                minimum=0.0,
                maximum=15.0,
            ),
            ParamSpec(
                "brake_decel",
                float,
                6.0,
                "the actor's deceleration while it slows (m/s2); above 4.5 is harder than "
                "a car brakes comfortably",
                minimum=1.0,
                maximum=12.0,
            ),
            _lateral(2.0),
            _reaction(1.0, "the ego"),
        ),
        roles="actor: the overtaking vehicle; target: the ego",
    )
)
_register(
    EventKind(
        "blocked_lane_change",
        "paper Scenario 1: the ego changes lanes to the right toward a slow vehicle in the "
        "target lane while the two vehicles behind it in its own lane close in fast",
        ("highway",),
        (
            _at(),
            ParamSpec(
                "gap",
                float,
                8.0,
                "bumper gap from the ego's front to the slow vehicle's rear when the lane "
                "change starts (m)",
                minimum=1.0,
                maximum=60.0,
            ),
            ParamSpec(
                "slow_diff",
                float,
                8.0,
                "the slow vehicle's speed below the ego's (m/s)",
                minimum=1.0,
                maximum=25.0,
            ),
            ParamSpec(
                "closing_diff",
                float,
                5.0,
                "the speed above the ego's of the two vehicles closing in behind it (m/s)",
                minimum=0.0,
                maximum=15.0,
            ),
            _lateral(2.0),
        ),
        roles="actor: the lane-changing ego; target: the slow vehicle in the target lane; "
        "others: the vehicles closing in behind",
    )
)
_register(
    EventKind(
        "hard_brake",
        "a leader brakes beyond comfortable deceleration (up to emergency) in front of a "
        "close follower that keeps its lane",
        ("highway",),
        (
            _at(),
            ParamSpec(
                "decel",
                float,
                8.0,
                "the leader's deceleration (m/s2); cars brake comfortably at 4.5, in an "
                "emergency at up to 9",
                minimum=2.0,
                maximum=15.0,
            ),
            ParamSpec(
                "to_speed",
                float,
                5.0,
                "speed the leader brakes down to (m/s)",
                minimum=0.0,
                maximum=30.0,
            ),
            ParamSpec(
                "max_headway",
                float,
                1.5,
                "largest time headway of the follower for a pair to qualify (s)",
                minimum=0.3,
                maximum=5.0,
            ),
            _reaction(1.0, "the follower"),
        ),
        roles="actor: the braking leader; target: its follower",
    )
)
_register(
    EventKind(
        "failed_yield",
        "a vehicle ignores the right of way of a chosen foe: at the intersection a minor-road "
        "vehicle crossing the main road (priority control) or a left-turner across oncoming "
        "traffic; at the roundabout an entering vehicle against circulating traffic. Its speed "
        "is steered so that it reaches the conflict point at the foe's time plus time_gap",
        ("intersection", "roundabout", "city"),
        (
            _at(),
            ParamSpec(
                "variant",
                str,
                "auto",
                "intersection and city: 'minor' (minor road vs main road, at a priority "
                "junction), 'turn' (left turn vs oncoming), 'auto' = minor with priority "
                "control, turn with signals; the roundabout always uses entry vs ring (in the "
                "city the event happens at the grid's crossings, not at its roundabouts)",
                choices=("auto", "minor", "turn"),
            ),
            ParamSpec(
                "time_gap",
                float,
                0.0,
                "the actor's planned arrival at the conflict point after the foe's (s); "
                "0 = both at once",
                minimum=-3.0,
                maximum=3.0,
            ),
            ParamSpec(
                "entry_speed",
                float,
                0.0,
                "aggressive entry: the actor's speed at least this while it crosses (m/s); "
                "0 = only the timing",
                minimum=0.0,
                maximum=20.0,
            ),
        ),
        roles="actor: the vehicle that fails to yield; target: the foe with right of way",
    )
)
_register(
    EventKind(
        "red_light_run",
        "a vehicle approaching a red signal drives through it into crossing traffic that has "
        "green; its speed is steered to meet a chosen foe at the conflict point",
        ("intersection", "city"),
        (
            _at(),
            ParamSpec(
                "time_gap",
                float,
                0.0,
                "the actor's planned arrival at the conflict point after the foe's (s)",
                minimum=-3.0,
                maximum=3.0,
            ),
        ),
        fits=lambda family, params: _signal_only(family, params),
        roles="actor: the red-light runner; target: the crossing foe with green",
    )
)
_register(
    EventKind(
        "pedestrian_emergence",
        "a pedestrian steps onto the road at the crossing, against its right of way, in front "
        "of an approaching vehicle and walks (or runs) across",
        ("intersection", "city"),
        (
            _at(),
            ParamSpec(
                "time_to_arrival",
                float,
                1.5,
                "the vehicle's time to reach the pedestrian's path, at its current speed, "
                "when the pedestrian steps into its lane (s)",
                minimum=0.2,
                maximum=6.0,
            ),
            ParamSpec(
                "walk_speed",
                float,
                2.0,
                "the pedestrian's speed across the road (m/s); 1.3 walking, 3+ running",
                minimum=0.5,
                maximum=5.0,
            ),
            ParamSpec(
                "distracted",
                bool,
                False,
                "the driver does not see the pedestrian (junctionModel.ignoreIDs names it)",
            ),
        ),
        roles="actor: the pedestrian (created by the event); target: the approaching vehicle",
        fits=_crossings,
    )
)


def _failed_yield_check(family: str, params: Mapping[str, object], ev: Mapping) -> str | None:
    if family == "intersection" and ev["variant"] == "minor" and params["control"] != "priority":
        return "variant=minor needs control=priority (with signals use variant=turn)"
    if family == "city":
        controls = _city_controls(params)
        if ev["variant"] == "minor" and "priority" not in controls:
            return "variant=minor needs a priority junction; this city has none"
        if all(c == "roundabout" for c in controls):
            return "it happens at the city's crossings, and every junction here is a roundabout"
    if family == "roundabout" and ev["variant"] not in ("auto",):
        return "the roundabout has one variant (entry vs ring); leave variant=auto"
    return None


_CHECKS: dict[str, Callable[[str, Mapping[str, object], Mapping], str | None]] = {
    "failed_yield": _failed_yield_check,
}


@dataclass(frozen=True)
class EventSpec:
    """One event of a run: its kind and its resolved parameters (JSON-able)."""

    kind: str
    params: tuple[tuple[str, object], ...] = ()

    @property
    def values(self) -> dict[str, object]:
        return dict(self.params)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "params": self.values}

    def __str__(self) -> str:
        body = ",".join(f"{k}={v}" for k, v in self.params)
        return f"{self.kind}:{body}" if body else self.kind


def get_kind(name: str) -> EventKind:
    try:
        return KINDS[name]
    except KeyError:
        raise EventError(
            f"unknown event kind {name!r}; allowed: {', '.join(sorted(KINDS))}"
        ) from None


def parse_event(text: str) -> tuple[str, dict[str, str]]:
    """``KIND[:param=value,...]`` -> (kind, raw params); raises EventError if malformed."""
    raw = text.strip()
    kind, sep, body = raw.partition(":")
    kind = kind.strip()
    if not kind:
        raise EventError(f"--event expects KIND[:param=value,...], got {text!r}")
    get_kind(kind)
    params: dict[str, str] = {}
    if sep and not body.strip():
        raise EventError(f"--event {text!r}: nothing after ':'; expected param=value,...")
    for item in body.split(",") if body.strip() else []:
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key or not value:
            raise EventError(f"--event {text!r}: expected param=value, got {item.strip()!r}")
        if key in params:
            raise EventError(f"--event {text!r}: parameter {key!r} given twice")
        params[key] = value
    return kind, params


def resolve_event(
    family: str,
    scenario_params: Mapping[str, object],
    kind_name: str,
    raw: Mapping[str, object] | None = None,
) -> EventSpec:
    """Check that the event fits the family and fill in its defaults."""
    kind = get_kind(kind_name)
    if family not in kind.families:
        raise EventError(
            f"event {kind.name!r} does not fit the {family} family; it fits "
            f"{', '.join(kind.families)} (events for {family}: "
            f"{', '.join(k.name for k in KINDS.values() if family in k.families)})"
        )
    reason = kind.fits(family, scenario_params)
    if reason:
        raise EventError(f"event {kind.name!r} does not fit this {family}: {reason}")
    specs = {p.name: p for p in kind.params}
    values = {p.name: p.default for p in kind.params}
    for key, value in (raw or {}).items():
        if key not in specs:
            raise EventError(
                f"event {kind.name!r}: unknown parameter {key!r}; allowed: {', '.join(specs)}"
            )
        try:
            values[key] = specs[key].coerce(f"event {kind.name!r}", value)
        except ScenarioError as exc:
            raise EventError(str(exc)) from None
    check = _CHECKS.get(kind.name)
    if check is not None:
        reason = check(family, scenario_params, values)
        if reason:
            raise EventError(f"event {kind.name!r} does not fit this {family}: {reason}")
    return EventSpec(kind.name, tuple(values.items()))


def resolve_events(
    family: str,
    scenario_params: Mapping[str, object],
    events: Iterable[object],
    duration: float | None = None,
) -> tuple[EventSpec, ...]:
    """Accepts ``"KIND:p=v"`` strings, ``(kind, params)`` pairs, dicts (``{"kind": K,
    "params": {...}}`` or, as a campaign file's tables, ``{"kind": K, "p": v}``) or
    EventSpecs. With ``duration`` (the run's, s), an event that would start at or after
    the end of the run is refused: it could never happen."""
    out = []
    for ev in events:
        if isinstance(ev, EventSpec):
            kind, raw = ev.kind, ev.values
        elif isinstance(ev, str):
            kind, raw = parse_event(ev)
        elif isinstance(ev, Mapping):
            kind = ev.get("kind")
            flat = {key: value for key, value in ev.items() if key not in ("kind", "params")}
            if "params" in ev and flat:
                raise EventError(
                    f"event {kind!r}: parameters go either under 'params' or beside 'kind', "
                    f"not both (beside it: {', '.join(map(str, flat))})"
                )
            raw = ev.get("params", flat)
            if not isinstance(raw, Mapping):
                raise EventError(f"event {kind!r}: 'params' must be a mapping of name to value")
        else:
            kind, raw = ev  # type: ignore[misc]
        out.append(resolve_event(family, scenario_params, str(kind), raw))
    if duration is not None:
        for spec in out:
            at = spec.values.get("at")
            if at is not None and float(at) >= duration:
                raise EventError(
                    f"event {spec.kind!r}: at={float(at):g} s is not before the end of the run "
                    f"({duration:g} s), so it could never happen"
                )
    return tuple(out)


def catalogue() -> dict[str, dict]:
    """JSON-able listing of every kind (for ``risknet scenarios --json``)."""
    return {
        k.name: {
            "description": k.description,
            "families": list(k.families),
            "roles": k.roles,
            "params": {p.name: p.to_dict() for p in k.params},
            "requires": "control=signal" if k.name == "red_light_run" else None,
        }
        for k in KINDS.values()
    }
