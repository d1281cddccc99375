"""inD-like urban intersection: 4 arms (or a T-junction with 3), priority or signal control.

Geometry (net coordinates, metres): the junction centre "C" is at (0, 0); arm ends
at distance ``arm_length``: W (-L, 0), E (L, 0), N (0, L), S (0, -L) (S is dropped
for ``arms=3``). W-E is the main road. Every arm has a sidewalk and (optionally) a
bike lane on both directions; pedestrian crossings over every arm at the junction
with walking areas. Edge ids: ``<arm>_in`` (towards the centre), ``<arm>_out``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from . import demand as dm
from ._types import Demand, NetSource, ParamSpec, ScenarioFamily

ARM_DIRS = {"W": (-1.0, 0.0), "E": (1.0, 0.0), "N": (0.0, 1.0), "S": (0.0, -1.0)}
MAIN = ("W", "E")
#: vehicle classes allowed on road lanes (bicycles too where there is no bike lane)
ROAD_CLASSES = (
    "private passenger taxi evehicle delivery truck trailer bus coach motorcycle moped "
    "emergency authority"
)

PARAMS = (
    ParamSpec(
        "arms", int, 4, "number of arms (3 = T-junction without the south arm)", choices=(3, 4)
    ),
    ParamSpec(
        "control",
        str,
        "priority",
        "junction control: main-road priority or traffic light",
        choices=("priority", "signal"),
    ),
    ParamSpec("lanes", int, 1, "road lanes per direction on each arm", choices=(1, 2)),
    ParamSpec(
        "arm_length",
        float,
        120.0,
        "length of each arm from the junction centre (m)",
        minimum=50.0,
        maximum=500.0,
    ),
    ParamSpec(
        "speed_limit", float, 13.89, "speed limit (m/s); 13.89 = 50 km/h", minimum=5.0, maximum=25.0
    ),
    ParamSpec(
        "bike_lanes", bool, True, "add a bike lane on every arm (else bicycles use the road)"
    ),
    ParamSpec(
        "demand",
        float,
        400.0,
        "motor-vehicle inflow per main-road arm (W, E) (veh/h)",
        minimum=0.0,
        maximum=1500.0,
        affects_network=False,
    ),
    ParamSpec(
        "minor_ratio",
        float,
        0.5,
        "minor-road (N, S) inflow as a fraction of demand (fraction, 0..2)",
        minimum=0.0,
        maximum=2.0,
        affects_network=False,
    ),
    ParamSpec(
        "heavy_share",
        float,
        0.08,
        "share of trucks and buses among motor vehicles (fraction, 0..1)",
        minimum=0.0,
        maximum=1.0,
        affects_network=False,
    ),
    ParamSpec(
        "bike_demand",
        float,
        60.0,
        "bicycle inflow per arm (bicycles/h)",
        minimum=0.0,
        maximum=1000.0,
        affects_network=False,
    ),
    ParamSpec(
        "ped_demand",
        float,
        120.0,
        "pedestrians starting per arm (persons/h)",
        minimum=0.0,
        maximum=2000.0,
        affects_network=False,
    ),
)


def _arms(p: Mapping[str, object]) -> list[str]:
    four = int(p["arms"]) == 4  # type: ignore[arg-type]
    return ["W", "E", "N", "S"] if four else ["W", "E", "N"]


def network(p: Mapping[str, object]) -> NetSource:
    L = float(p["arm_length"])  # type: ignore[arg-type]
    v = float(p["speed_limit"])  # type: ignore[arg-type]
    n = int(p["lanes"])  # type: ignore[arg-type]
    arms = _arms(p)
    ctype = "traffic_light" if p["control"] == "signal" else "priority"
    nodes = [f'    <node id="C" x="0.00" y="0.00" type="{ctype}"/>']
    edges = []
    bike = ' bikeLaneWidth="1.60"' if p["bike_lanes"] else ""
    for a in arms:
        dx, dy = ARM_DIRS[a]
        nodes.append(f'    <node id="{a}" x="{dx * L:.2f}" y="{dy * L:.2f}" type="priority"/>')
        prio = 3 if a in MAIN else 2
        allow = ROAD_CLASSES if p["bike_lanes"] else ROAD_CLASSES + " bicycle"
        common = (
            f'numLanes="{n}" priority="{prio}" speed="{v:.2f}" width="3.25" allow="{allow}" '
            f'sidewalkWidth="2.50"{bike} type="highway.residential"'
        )
        edges.append(f'    <edge id="{a}_in" from="{a}" to="C" {common}/>')
        edges.append(f'    <edge id="{a}_out" from="C" to="{a}" {common}/>')
    # at a traffic light the crossings are signalled: netconvert wants them prioritised
    # (it warns and overrides "false" there)
    crossing_priority = "true" if p["control"] == "signal" else "false"
    crossings = [
        f'    <crossing node="C" edges="{a}_in {a}_out" priority="{crossing_priority}" '
        'width="4.00"/>'
        for a in arms
    ]
    nod = '<?xml version="1.0" encoding="UTF-8"?>\n<nodes>\n' + "\n".join(nodes) + "\n</nodes>\n"
    edg = '<?xml version="1.0" encoding="UTF-8"?>\n<edges>\n' + "\n".join(edges) + "\n</edges>\n"
    con = (
        '<?xml version="1.0" encoding="UTF-8"?>\n<connections>\n'
        + "\n".join(crossings)
        + "\n</connections>\n"
    )
    args = [
        "--node-files",
        "plain.nod.xml",
        "--edge-files",
        "plain.edg.xml",
        "--connection-files",
        "plain.con.xml",
        "--no-turnarounds",
        "true",
        "--junctions.corner-detail",
        "5",
        "--walkingareas",
        "true",
        "--tls.default-type",
        "static",
        "--junctions.limit-turn-speed",
        "5.5",
        "--default.junctions.radius",
        "9",
    ]
    files = (("plain.nod.xml", nod), ("plain.edg.xml", edg), ("plain.con.xml", con))
    return NetSource(files, tuple(args))


def sumo_options(p: Mapping[str, object]) -> tuple[str, ...]:
    return ("--pedestrian.model", "striping", "--pedestrian.striping.stripe-width", "0.65")


def demand(p: Mapping[str, object], rng: np.random.Generator, duration: float) -> Demand:
    arms = _arms(p)
    q = float(p["demand"])  # type: ignore[arg-type]
    heavy = float(p["heavy_share"])  # type: ignore[arg-type]
    qb = float(p["bike_demand"])  # type: ignore[arg-type]
    qp = float(p["ped_demand"])  # type: ignore[arg-type]
    L = float(p["arm_length"])  # type: ignore[arg-type]
    vmax = float(p["speed_limit"])  # type: ignore[arg-type]
    truck = dm.truck_type("truck", "normc(1,0.05,0.6,1.3)", min(vmax * 1.3, 25.0), 10.0)
    vtypes = [
        dm.car_type("car", "normc(1,0.1,0.6,1.4)"),
        truck,
        dm.bus_type("bus"),
        dm.bicycle_type("bicycle"),
        dm.pedestrian_type("ped"),
    ]

    def destinations(a: str) -> tuple[list[str], list[float]]:
        others = [b for b in arms if b != a]
        # straight (opposite arm) more likely than turning; main road more attractive
        opposite = {"W": "E", "E": "W", "N": "S", "S": "N"}[a]
        w = [(2.5 if b == opposite else 1.0) * (1.5 if b in MAIN else 1.0) for b in others]
        return others, w

    items: list[dm.Vehicle | dm.Person] = []
    for a in arms:
        dests, w = destinations(a)
        qa = q if a in MAIN else q * float(p["minor_ratio"])  # type: ignore[arg-type]
        for k, t in enumerate(dm.poisson_times(rng, qa, duration)):
            u = rng.random()
            vt = "car" if u >= heavy else ("truck" if rng.random() < 0.6 else "bus")
            b = dm.choose(rng, dests, w)
            items.append(
                dm.Vehicle(
                    float(t), f"veh.{a}.{k}", vt, [f"{a}_in", f"{b}_out"], "best", "base", "desired"
                )
            )
        # bicycles on bike lanes do not turn left across the traffic (in SUMO that
        # locks the junction); they ride straight or turn right
        bdests = [b for b in dests if not (p["bike_lanes"] and _is_left(a, b))] or dests
        bw = [w[dests.index(b)] for b in bdests]
        for k, t in enumerate(dm.poisson_times(rng, qb, duration)):
            b = dm.choose(rng, bdests, bw)
            items.append(
                dm.Vehicle(
                    float(t),
                    f"bike.{a}.{k}",
                    "bicycle",
                    [f"{a}_in", f"{b}_out"],
                    "best",
                    "base",
                    "desired",
                )
            )
        for k, t in enumerate(dm.poisson_times(rng, qp, duration, first_within=1.0)):
            # start on either sidewalk of this arm, anywhere along it, end on another arm
            # (or the far side of the same arm: that walk just crosses this arm)
            start = f"{a}_in" if rng.random() < 0.5 else f"{a}_out"
            pos = float(rng.uniform(5.0, L * 0.8))
            dpos = pos if start.endswith("_out") else L - pos  # distance from the centre
            b = dm.choose(rng, arms, [0.6 if x == a else 1.0 for x in arms])
            if b == a:
                end = f"{a}_out" if start.endswith("_in") else f"{a}_in"
            else:
                end = f"{b}_out" if rng.random() < 0.5 else f"{b}_in"
            epos = float(rng.uniform(5.0, L * 0.8))
            apos = epos if end.endswith("_out") else L - epos
            items.append(
                dm.Person(
                    float(t), f"ped.{a}.{k}", "ped", start, end, _clamp(dpos, L), _clamp(apos, L)
                )
            )
    header = f"intersection demand per arm: {q:g} veh/h, {qb:g} bicycles/h, {qp:g} pedestrians/h"
    return Demand(dm.vtypes_file(vtypes), dm.routes_file(items, header))


def _is_left(a: str, b: str) -> bool:
    """True if going from arm ``a`` to arm ``b`` is a left turn (right-hand traffic)."""
    ax, ay = ARM_DIRS[a]
    bx, by = ARM_DIRS[b]
    # heading in: -(ax, ay); heading out: (bx, by); left turn <=> cross product > 0
    return (-ax) * by - (-ay) * bx > 0.5


def _clamp(pos: float, L: float) -> float:
    # keep clear of the junction area at the edge's ends (edge length < arm length)
    return min(max(pos, 20.0), L - 25.0)


FAMILY = ScenarioFamily(
    name="intersection",
    description="inD-like urban intersection (4 arms or T), priority or traffic light, "
    "cars, trucks, buses, bicycles and pedestrians with sidewalks and crossings",
    params=PARAMS,
    network=network,
    demand=demand,
    sumo_options=sumo_options,
)
