"""City: a square grid of junctions (signals, priority, roundabouts) joined by arterials.

Geometry (net coordinates, metres): grid position (i, j), i, j in [0, size), sits
at (i * block_length, j * block_length). Neighbouring positions are joined by an
arterial of ``lanes`` lanes per direction; every position on the border gets a
stub of half a block to a fringe node, so every junction has four arms (W, E,
N, S) and traffic enters and leaves at the fringe. W-E arterials have priority
over N-S ones, so at a priority junction the N and S arms are the minor road
(as at the intersection family). Which position gets which control is drawn
from ``layout_seed`` (so it is part of the network and of its cache key).

Edge ids say where they are (``events`` rely on it): ``e<i>_<j>_<D>`` leaves
position (i, j) towards direction D (it enters the neighbour, or the fringe,
from the opposite arm); ``f<i>_<j>_<D>`` comes from the fringe into position
(i, j) on arm D. A roundabout position has four ring nodes ``J<i>_<j>_<D>`` at
``ring_radius`` from its centre, joined counter-clockwise by ``r<i>_<j>_<D><D'>``;
other positions are one node ``J<i>_<j>``.

Demand: explicit routes (L-shaped, no U-turns), so the same seed gives the same
route file and SUMO does no routing. ``demand`` road users are in the network
at t = 0 (random free positions) and new ones arrive at the rate the first
ones are expected to leave, so the count stays near ``demand``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import numpy as np

from . import demand as dm
from ._types import Demand, NetSource, ParamSpec, ScenarioError, ScenarioFamily

STEP = {"E": (1, 0), "N": (0, 1), "W": (-1, 0), "S": (0, -1)}
OPPOSITE = {"E": "W", "W": "E", "N": "S", "S": "N"}
CCW = ("E", "N", "W", "S")  # ring order, driven counter-clockwise (right-hand traffic)
ROAD_CLASSES = (
    "private passenger taxi evehicle delivery truck trailer bus coach motorcycle moped "
    "emergency authority bicycle"
)
LANE_WIDTH = 3.25  # [m]
#: [veh/lane-km] the most road users ``demand`` may ask for (one per 25 m of lane)
MAX_DENSITY = 40.0

PARAMS = (
    ParamSpec("size", int, 4, "junctions per side of the square grid", minimum=2, maximum=24),
    ParamSpec(
        "block_length",
        float,
        150.0,
        "distance between neighbouring junctions (m)",
        minimum=80.0,
        maximum=500.0,
    ),
    ParamSpec("lanes", int, 2, "lanes per direction on every arterial", choices=(1, 2)),
    ParamSpec(
        "speed_limit", float, 13.89, "speed limit (m/s); 13.89 = 50 km/h", minimum=5.0, maximum=25.0
    ),
    ParamSpec(
        "signal_share",
        float,
        0.4,
        "share of junctions with traffic lights (fraction, 0..1)",
        minimum=0.0,
        maximum=1.0,
    ),
    ParamSpec(
        "roundabout_share",
        float,
        0.2,
        "share of junctions that are roundabouts (fraction, 0..1; the rest have "
        "main-road priority)",
        minimum=0.0,
        maximum=1.0,
    ),
    ParamSpec("layout_seed", int, 0, "which junction gets which control (seed)", minimum=0),
    ParamSpec(
        "pedestrians",
        bool,
        True,
        "sidewalks on every arterial and crossings at every junction but the roundabouts",
    ),
    ParamSpec(
        "demand",
        int,
        150,
        "road users (cars, trucks, buses, bicycles) in the network at once (veh); "
        f"at most {MAX_DENSITY:g} per lane-km",
        minimum=0,
        maximum=40_000,
        affects_network=False,
    ),
    ParamSpec(
        "heavy_share",
        float,
        0.06,
        "share of trucks and buses among motor vehicles (fraction, 0..1)",
        minimum=0.0,
        maximum=1.0,
        affects_network=False,
    ),
    ParamSpec(
        "bike_share",
        float,
        0.05,
        "share of bicycles among the road users (fraction, 0..1)",
        minimum=0.0,
        maximum=1.0,
        affects_network=False,
    ),
    ParamSpec(
        "ped_demand",
        float,
        60.0,
        "pedestrians starting per junction with crossings (persons/h); needs pedestrians",
        minimum=0.0,
        maximum=2000.0,
        affects_network=False,
    ),
)

_EDGE = re.compile(r"^([ef])(\d+)_(\d+)_([ENWS])$")


def layout(p: Mapping[str, object]) -> dict[tuple[int, int], str]:
    """The control of every grid position: "signal", "priority" or "roundabout"."""
    n = int(p["size"])  # type: ignore[arg-type]
    cells = [(i, j) for j in range(n) for i in range(n)]
    order = np.random.default_rng(int(p["layout_seed"])).permutation(len(cells))  # type: ignore[arg-type]
    n_rb = round(float(p["roundabout_share"]) * len(cells))  # type: ignore[arg-type]
    n_sig = round(float(p["signal_share"]) * len(cells))  # type: ignore[arg-type]
    out = {}
    for rank, k in enumerate(order.tolist()):
        out[cells[k]] = (
            "roundabout" if rank < n_rb else "signal" if rank < n_rb + n_sig else "priority"
        )
    return out


def junction_id(i: int, j: int) -> str:
    return f"J{i}_{j}"


def edge_arms(edge: str) -> tuple[tuple[str, str] | None, tuple[str, str] | None]:
    """(junction it leaves, arm), (junction it enters, arm) of an arterial edge id.

    Either is None where the edge meets the fringe; both are None for other edges
    (ring and internal edges).
    """
    m = _EDGE.match(edge)
    if m is None:
        return None, None
    kind, i, j, d = m.group(1), int(m.group(2)), int(m.group(3)), m.group(4)
    if kind == "f":
        return None, (junction_id(i, j), d)
    # which neighbours exist is not known from the id alone: the caller's junction
    # set decides (an entry into a fringe node names no grid junction)
    di, dj = STEP[d]
    return (junction_id(i, j), d), (junction_id(i + di, j + dj), OPPOSITE[d])


def in_edges(p: Mapping[str, object], i: int, j: int) -> dict[str, str]:
    """The edges entering position (i, j), by arm."""
    n = int(p["size"])  # type: ignore[arg-type]
    out = {}
    for d, (di, dj) in STEP.items():
        ni, nj = i + di, j + dj
        inside = 0 <= ni < n and 0 <= nj < n
        out[d] = f"e{ni}_{nj}_{OPPOSITE[d]}" if inside else f"f{i}_{j}_{d}"
    return out


def _ring_radius(block: float) -> float:
    return min(max(0.12 * block, 10.0), 20.0)


def _nodes(p: Mapping[str, object], ctl: Mapping[tuple[int, int], str]) -> list[str]:
    n, b = int(p["size"]), float(p["block_length"])  # type: ignore[arg-type]
    r = _ring_radius(b)
    out = []
    for (i, j), c in ctl.items():
        x, y = i * b, j * b
        if c == "roundabout":
            for d, (dx, dy) in STEP.items():
                out.append((f"J{i}_{j}_{d}", x + r * dx, y + r * dy, "priority"))
        else:
            out.append((junction_id(i, j), x, y, "traffic_light" if c == "signal" else "priority"))
        for d, (dx, dy) in STEP.items():
            if not (0 <= i + dx < n and 0 <= j + dy < n):
                out.append((f"F{i}_{j}_{d}", x + 0.5 * b * dx, y + 0.5 * b * dy, "priority"))
    return [f'    <node id="{k}" x="{x:.2f}" y="{y:.2f}" type="{t}"/>' for k, x, y, t in out]


def _end(ctl, i: int, j: int, d: str) -> str:
    """The node where position (i, j)'s arm ``d`` ends (a ring node at a roundabout)."""
    return f"J{i}_{j}_{d}" if ctl[(i, j)] == "roundabout" else junction_id(i, j)


def _edge(eid: str, frm: str, to: str, prio: int, common: str) -> str:
    return f'    <edge id="{eid}" from="{frm}" to="{to}" priority="{prio}" {common}/>'


def _edges(p: Mapping[str, object], ctl: Mapping[tuple[int, int], str]) -> list[str]:
    n, b = int(p["size"]), float(p["block_length"])  # type: ignore[arg-type]
    sidewalk = ' sidewalkWidth="2.50"' if p["pedestrians"] else ""
    common = (
        f'numLanes="{int(p["lanes"])}" speed="{float(p["speed_limit"]):.2f}" '  # type: ignore[arg-type]
        f'width="{LANE_WIDTH}" allow="{ROAD_CLASSES}"{sidewalk} type="highway.secondary"'
    )
    r = _ring_radius(b)
    out, rings = [], []
    for (i, j), c in ctl.items():
        for d, (di, dj) in STEP.items():
            prio = 3 if d in ("E", "W") else 2
            a = _end(ctl, i, j, d)
            if 0 <= i + di < n and 0 <= j + dj < n:
                to = _end(ctl, i + di, j + dj, OPPOSITE[d])
                out.append(_edge(f"e{i}_{j}_{d}", a, to, prio, common))
            else:
                fringe = f"F{i}_{j}_{d}"
                out.append(_edge(f"e{i}_{j}_{d}", a, fringe, prio, common))
                out.append(_edge(f"f{i}_{j}_{d}", fringe, a, prio, common))
        if c == "roundabout":
            ids = []
            for k, d in enumerate(CCW):
                d2 = CCW[(k + 1) % 4]
                a0 = k * math.pi / 2
                pts = [a0 + (math.pi / 2) * s / 9 for s in range(10)]
                shape = " ".join(
                    f"{i * b + r * math.cos(t):.2f},{j * b + r * math.sin(t):.2f}" for t in pts
                )
                ids.append(f"r{i}_{j}_{d}{d2}")
                out.append(
                    f'    <edge id="r{i}_{j}_{d}{d2}" from="J{i}_{j}_{d}" to="J{i}_{j}_{d2}" '
                    f'priority="4" numLanes="1" speed="{min(math.sqrt(2.5 * r), 13.89):.2f}" '
                    f'width="4.00" allow="{ROAD_CLASSES}"{sidewalk} shape="{shape}"/>'
                )
            nodes = " ".join(f"J{i}_{j}_{d}" for d in CCW)
            rings.append(f'    <roundabout nodes="{nodes}" edges="{" ".join(ids)}"/>')
    return out + rings


def network(p: Mapping[str, object]) -> NetSource:
    ctl = layout(p)
    nod = '<?xml version="1.0" encoding="UTF-8"?>\n<nodes>\n' + "\n".join(_nodes(p, ctl))
    edg = '<?xml version="1.0" encoding="UTF-8"?>\n<edges>\n' + "\n".join(_edges(p, ctl))
    files = [("plain.nod.xml", nod + "\n</nodes>\n"), ("plain.edg.xml", edg + "\n</edges>\n")]
    args = ["--node-files", "plain.nod.xml", "--edge-files", "plain.edg.xml"]
    if p["pedestrians"]:
        crossings = []
        for (i, j), c in ctl.items():
            if c == "roundabout":
                continue
            ins = in_edges(p, i, j)
            for d in STEP:
                crossings.append(
                    f'    <crossing node="J{i}_{j}" edges="{ins[d]} e{i}_{j}_{d}" '
                    f'priority="{str(c == "signal").lower()}" width="4.00"/>'
                )
        con = '<?xml version="1.0" encoding="UTF-8"?>\n<connections>\n' + "\n".join(crossings)
        files.append(("plain.con.xml", con + "\n</connections>\n"))
        args += ["--connection-files", "plain.con.xml", "--walkingareas", "true"]
    args += [
        "--no-turnarounds", "true",
        "--junctions.corner-detail", "5",
        "--tls.default-type", "static",
        "--junctions.limit-turn-speed", "5.5",
        "--roundabouts.guess", "false",
    ]  # fmt: skip
    return NetSource(tuple(files), tuple(args))


def lane_km(p: Mapping[str, object]) -> float:
    """Lane length of the arterials and fringe stubs (km), rings and junctions left out."""
    n, b = int(p["size"]), float(p["block_length"])  # type: ignore[arg-type]
    directed = 4 * n * (n - 1) * b + 8 * n * 0.5 * b  # [m] inner links both ways + stubs
    return directed * int(p["lanes"]) / 1000.0  # type: ignore[arg-type]


def check(p: Mapping[str, object]) -> None:
    if float(p["signal_share"]) + float(p["roundabout_share"]) > 1.0 + 1e-9:  # type: ignore[arg-type]
        raise ScenarioError(
            "city: signal_share + roundabout_share must be at most 1 (the rest have priority)"
        )
    most = int(MAX_DENSITY * lane_km(p))
    if int(p["demand"]) > most:  # type: ignore[arg-type]
        raise ScenarioError(
            f"city: demand={p['demand']} road users do not fit a size={p['size']} grid of "
            f"block_length={float(p['block_length']):g} m with lanes={p['lanes']} "  # type: ignore[arg-type]
            f"(at most {most}); raise size or block_length, or lower demand"
        )


def _route(p, ctl, o: str, d: str, x_first: bool) -> list[str] | None:
    """Edges from origin edge ``o`` to destination edge ``d`` along an L, or None if the
    L would need a U-turn."""
    (_, (j0, h_in)), ((j1, h_out), _) = edge_arms(o), edge_arms(d)  # type: ignore[misc]
    i0, k0 = map(int, j0[1:].split("_"))
    i1, k1 = map(int, j1[1:].split("_"))
    dx, dy = i1 - i0, k1 - k0
    mx = ["E" if dx > 0 else "W"] * abs(dx)
    my = ["N" if dy > 0 else "S"] * abs(dy)
    moves = (mx + my if x_first else my + mx) + [h_out]
    heading = OPPOSITE[h_in]  # the arm entered from is behind the vehicle
    route, (i, k) = [o], (i0, k0)
    for m in moves:
        if m == OPPOSITE[heading]:
            return None
        if ctl[(i, k)] == "roundabout":
            a = CCW.index(OPPOSITE[heading])
            while CCW[a % 4] != m:
                route.append(f"r{i}_{k}_{CCW[a % 4]}{CCW[(a + 1) % 4]}")
                a += 1
        route.append(f"e{i}_{k}_{m}")
        heading = m
        i, k = i + STEP[m][0], k + STEP[m][1]
    return route


def _od_edges(p: Mapping[str, object]) -> tuple[list[str], list[str]]:
    """Possible origins (edges that lead into a junction) and destinations (edges that
    leave one), both in a fixed order."""
    n = int(p["size"])  # type: ignore[arg-type]
    origins, dests = [], []
    for j in range(n):
        for i in range(n):
            ins = in_edges(p, i, j)
            origins += [ins[d] for d in STEP]
            dests += [f"e{i}_{j}_{d}" for d in STEP]
    return origins, dests


def _draw_route(p, ctl, rng, origins, dests) -> list[str]:
    while True:
        o = origins[int(rng.integers(len(origins)))]
        d = dests[int(rng.integers(len(dests)))]
        x_first = bool(rng.random() < 0.5)
        route = _route(p, ctl, o, d, x_first) or _route(p, ctl, o, d, not x_first)
        if route is not None:
            return route


def demand(p: Mapping[str, object], rng: np.random.Generator, duration: float) -> Demand:
    ctl = layout(p)
    origins, dests = _od_edges(p)
    n = int(p["demand"])  # type: ignore[arg-type]
    heavy, bikes = float(p["heavy_share"]), float(p["bike_share"])  # type: ignore[arg-type]
    b, v = float(p["block_length"]), float(p["speed_limit"])  # type: ignore[arg-type]
    truck = dm.truck_type("truck", "normc(1,0.05,0.6,1.3)", min(v * 1.3, 25.0), 10.0)
    vtypes = [dm.car_type("car", "normc(1,0.1,0.6,1.4)"), truck, dm.bus_type("bus"),
              dm.bicycle_type("bicycle"), dm.pedestrian_type("ped")]  # fmt: skip
    items: list[dm.Vehicle | dm.Person] = []

    def add(t: float, k: int) -> float:
        route = _draw_route(p, ctl, rng, origins, dests)
        u = rng.random()
        vt = "bicycle" if u < bikes else "car"
        if vt == "car" and rng.random() < heavy:
            vt = "truck" if rng.random() < 0.6 else "bus"
        items.append(dm.Vehicle(t, f"veh.{k}", vt, route, "best", "random_free", "max"))
        # expected time in the network: a block at half the limit (stops, turns)
        return (len(route) - 1) * b / (0.5 * (min(v, 6.0) if vt == "bicycle" else v))

    # the initial fill: all of them in the first second, anywhere on their first edge
    trip_s = [add(float(t), k) for k, t in enumerate(np.sort(rng.uniform(0.0, 0.9, n)))]
    if n and duration > 1.0:
        rate_per_h = 3600.0 * n / max(float(np.mean(trip_s)), 1.0)
        for k, t in enumerate(dm.poisson_times(rng, rate_per_h, duration - 1.0), start=n):
            add(1.0 + float(t), k)
    if p["pedestrians"]:
        items += _pedestrians(p, ctl, rng, duration)
    ped = float(p["ped_demand"])  # type: ignore[arg-type]
    header = f"city demand: {n} road users at once, {ped:g} pedestrians/h per junction"
    return Demand(dm.vtypes_file(vtypes), dm.routes_file(items, header))


def _pedestrians(p, ctl, rng, duration: float) -> list[dm.Person]:
    """Walks from one arm of a junction with crossings to another of its arms (or across
    the same arm), starting and ending within the half block next to the junction."""
    b = float(p["block_length"])  # type: ignore[arg-type]
    out = []
    for (i, j), c in sorted(ctl.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        if c == "roundabout":
            continue
        ins = in_edges(p, i, j)
        times = dm.poisson_times(rng, float(p["ped_demand"]), duration, first_within=1.0)  # type: ignore[arg-type]
        for k, t in enumerate(times):
            a, z = CCW[int(rng.integers(4))], CCW[int(rng.integers(4))]
            start_in, end_in = bool(rng.random() < 0.5), bool(rng.random() < 0.5)
            if a == z and start_in == end_in:
                end_in = not start_in  # the far side of the same arm: a walk across it
            start = ins[a] if start_in else f"e{i}_{j}_{a}"
            end = ins[z] if end_in else f"e{i}_{j}_{z}"
            pos = [
                _near(p, e, entering, float(rng.uniform(10.0, 0.4 * b)))
                for e, entering in ((start, start_in), (end, end_in))
            ]
            out.append(dm.Person(float(t), f"ped.{i}_{j}.{k}", "ped", start, end, *pos))
    return out


def _near(p, edge: str, entering: bool, offset: float) -> float:
    """A position ``offset`` metres from the junction end of ``edge`` (which enters the
    junction, or leaves it), kept clear of both ends' junction areas."""
    n, b = int(p["size"]), float(p["block_length"])  # type: ignore[arg-type]
    m = _EDGE.match(edge)
    assert m is not None
    i, j, d = int(m.group(2)), int(m.group(3)), m.group(4)
    stub = m.group(1) == "f" or not (0 <= i + STEP[d][0] < n and 0 <= j + STEP[d][1] < n)
    length = 0.5 * b if stub else b
    pos = length - offset if entering else offset
    return min(max(pos, 5.0), length - 35.0)


def sumo_options(p: Mapping[str, object]) -> tuple[str, ...]:
    if not p["pedestrians"]:
        return ()
    return ("--pedestrian.model", "striping", "--pedestrian.striping.stripe-width", "0.65")


FAMILY = ScenarioFamily(
    name="city",
    description="a grid of signalised and priority junctions and roundabouts joined by "
    "arterials, with fringe entries; cars, trucks, buses, bicycles and pedestrians, up to "
    "tens of thousands of road users at once",
    params=PARAMS,
    network=network,
    demand=demand,
    sumo_options=sumo_options,
    check=check,
)
