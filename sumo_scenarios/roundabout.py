"""rounD-like roundabout: circular ring, 4 arms with separated entry and exit.

Geometry (net coordinates, metres): the ring centre is (0, 0); the ring's centre
line has radius ``radius`` and is driven counter-clockwise (right-hand traffic).
Arm k (E, N, W, S at 0, 90, 180, 270 degrees) meets the ring at two nodes: the
exit node ``X<k>`` at angle theta_k - delta and the entry node ``N<k>`` at theta_k + delta
(a splitter island between them). Arm ends lie ``arm_length`` metres outside the
ring. Ring edges carry shape points every <= 5 degrees, so the ring is circular.
Edge ids: ``<arm>_in``, ``<arm>_out`` and ring edges ``ring_<from>_<to>``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from . import demand as dm
from ._types import Demand, NetSource, ParamSpec, ScenarioFamily

ARMS = ("E", "N", "W", "S")
LANE_WIDTH = 3.5
ROAD_CLASSES = (
    "private passenger taxi evehicle delivery truck trailer bus coach motorcycle moped "
    "emergency authority"
)

PARAMS = (
    ParamSpec("ring_lanes", int, 1, "lanes on the ring (and on the arms)", choices=(1, 2)),
    ParamSpec(
        "radius", float, 25.0, "radius of the ring's centre line (m)", minimum=10.0, maximum=60.0
    ),
    ParamSpec(
        "arm_length",
        float,
        100.0,
        "length of each arm outside the ring (m)",
        minimum=40.0,
        maximum=500.0,
    ),
    ParamSpec(
        "speed_limit",
        float,
        13.89,
        "speed limit on the arms (m/s); the ring's limit "
        "is sqrt(2.5 m/s2 * radius) clipped to [5, speed_limit]",
        minimum=5.0,
        maximum=25.0,
    ),
    ParamSpec(
        "demand",
        float,
        400.0,
        "inflow per arm (veh/h)",
        minimum=0.0,
        maximum=1500.0,
        affects_network=False,
    ),
    ParamSpec(
        "heavy_share",
        float,
        0.05,
        "share of trucks and buses (fraction, 0..1)",
        minimum=0.0,
        maximum=1.0,
        affects_network=False,
    ),
)


def _delta(R: float) -> float:
    return min(max(6.0 / R, 0.08), 0.35)  # half angle between exit and entry nodes (rad)


def _ring_speed(p: Mapping[str, object]) -> float:
    R = float(p["radius"])  # type: ignore[arg-type]
    return min(max(math.sqrt(2.5 * R), 5.0), float(p["speed_limit"]))  # type: ignore[arg-type]


def network(p: Mapping[str, object]) -> NetSource:
    R = float(p["radius"])  # type: ignore[arg-type]
    A = float(p["arm_length"])  # type: ignore[arg-type]
    n = int(p["ring_lanes"])  # type: ignore[arg-type]
    v = float(p["speed_limit"])  # type: ignore[arg-type]
    vr = _ring_speed(p)
    d = _delta(R)
    nodes: list[tuple[str, float, float]] = []
    ring_pts: list[tuple[str, float]] = []  # (node id, angle) in ccw order
    edges: list[str] = []
    # lateral offset of each carriageway's centre at the far end
    half_arm = n * LANE_WIDTH / 2 + 1.0
    for k, a in enumerate(ARMS):
        th = k * math.pi / 2
        ring_pts += [(f"X{a}", th - d), (f"N{a}", th + d)]
        ux, uy = math.cos(th), math.sin(th)
        nx, ny = -uy, ux
        r_far = R + A
        nodes.append((f"{a}_from", r_far * ux + half_arm * nx, r_far * uy + half_arm * ny))
        nodes.append((f"{a}_to", r_far * ux - half_arm * nx, r_far * uy - half_arm * ny))
    for nid, ang in ring_pts:
        nodes.append((nid, R * math.cos(ang), R * math.sin(ang)))
    ring_ids = []
    m = len(ring_pts)
    for i in range(m):
        (n0, a0), (n1, a1) = ring_pts[i], ring_pts[(i + 1) % m]
        if a1 <= a0:
            a1 += 2 * math.pi
        steps = max(2, math.ceil((a1 - a0) / math.radians(5.0)))
        angles = [a0 + (a1 - a0) * s / steps for s in range(steps + 1)]
        shape = " ".join(f"{R * math.cos(a):.2f},{R * math.sin(a):.2f}" for a in angles)
        eid = f"ring_{n0}_{n1}"
        ring_ids.append(eid)
        edges.append(
            f'    <edge id="{eid}" from="{n0}" to="{n1}" numLanes="{n}" priority="3" '
            f'speed="{vr:.2f}" width="{LANE_WIDTH}" spreadType="center" '
            f'allow="{ROAD_CLASSES} bicycle" shape="{shape}"/>'
        )
    for k, a in enumerate(ARMS):
        th = k * math.pi / 2
        # approach: straight from the far end, then bend into the entry node
        common = (
            f'numLanes="{n}" priority="2" speed="{v:.2f}" width="{LANE_WIDTH}" '
            f'spreadType="center" allow="{ROAD_CLASSES} bicycle"'
        )
        edges.append(f'    <edge id="{a}_in" from="{a}_from" to="N{a}" {common}/>')
        edges.append(f'    <edge id="{a}_out" from="X{a}" to="{a}_to" {common}/>')
    ring_nodes = " ".join(nid for nid, _ in ring_pts)
    nod = (
        '<?xml version="1.0" encoding="UTF-8"?>\n<nodes>\n'
        + "".join(
            f'    <node id="{i}" x="{x:.2f}" y="{y:.2f}" type="priority"/>\n' for i, x, y in nodes
        )
        + "</nodes>\n"
    )
    edg = (
        '<?xml version="1.0" encoding="UTF-8"?>\n<edges>\n' + "\n".join(edges) + "\n"
        f'    <roundabout nodes="{ring_nodes}" edges="{" ".join(ring_ids)}"/>\n</edges>\n'
    )
    args = [
        "--node-files",
        "plain.nod.xml",
        "--edge-files",
        "plain.edg.xml",
        "--no-turnarounds",
        "true",
        "--junctions.corner-detail",
        "5",
        "--roundabouts.guess",
        "false",
    ]
    return NetSource((("plain.nod.xml", nod), ("plain.edg.xml", edg)), tuple(args))


def ring_route(src: str, dst: str) -> list[str]:
    """Edges from arm ``src`` (entry) around the ring to arm ``dst`` (exit)."""
    pts = []
    for a in ARMS:
        pts += [f"X{a}", f"N{a}"]
    i = pts.index(f"N{src}")
    route = [f"{src}_in"]
    while True:
        n0, n1 = pts[i % len(pts)], pts[(i + 1) % len(pts)]
        route.append(f"ring_{n0}_{n1}")
        i += 1
        if n1 == f"X{dst}":
            break
    route.append(f"{dst}_out")
    return route


def demand(p: Mapping[str, object], rng: np.random.Generator, duration: float) -> Demand:
    q = float(p["demand"])  # type: ignore[arg-type]
    heavy = float(p["heavy_share"])  # type: ignore[arg-type]
    vtypes = [
        dm.car_type("car", "normc(1,0.1,0.6,1.4)"),
        dm.truck_type("truck", "normc(1,0.05,0.6,1.3)", 22.0, 10.0),
        dm.bus_type("bus"),
    ]
    items: list[dm.Vehicle] = []
    for k, a in enumerate(ARMS):
        # exits: first (right), second (straight), third (left), U-turn rarely
        dests = [ARMS[(k + j) % 4] for j in (1, 2, 3, 0)]
        w = [0.3, 0.4, 0.25, 0.05]
        for i, t in enumerate(dm.poisson_times(rng, q, duration)):
            u = rng.random()
            vt = "car" if u >= heavy else ("truck" if rng.random() < 0.6 else "bus")
            b = dm.choose(rng, dests, w)
            items.append(
                dm.Vehicle(
                    float(t), f"veh.{a}.{i}", vt, ring_route(a, b), "best", "base", "desired"
                )
            )
    header = f"roundabout demand: {q:g} veh/h per arm"
    return Demand(dm.vtypes_file(vtypes), dm.routes_file(items, header))


FAMILY = ScenarioFamily(
    name="roundabout",
    description="rounD-like roundabout, circular ring with 1 or 2 lanes, 4 arms with "
    "separated entries and exits, cars, trucks and buses",
    params=PARAMS,
    network=network,
    demand=demand,
)
