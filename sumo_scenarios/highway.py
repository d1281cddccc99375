"""highD-like motorway: two separated one-way carriageways, optional on-ramp.

Geometry (net coordinates, metres, no offset normalisation):
* eastbound carriageway (+x) from x=0 to x=length, left border at y=-median/2,
  lanes spread to the right (towards -y);
* westbound carriageway (-x) from x=length to x=0, left border at y=+median/2,
  lanes spread towards +y;
* the recorded segment (``record_area``) of ``record_length`` metres is centred at
  x=length/2 and spans both carriageways;
* optional on-ramp (eastbound): a single-lane ramp joins as an acceleration lane
  350 m before the recorded segment; the acceleration lane (250 m) ends 100 m
  before the recorded segment.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from . import demand as dm
from ._types import Demand, NetSource, ParamSpec, ScenarioError, ScenarioFamily

LANE_WIDTH = 3.5
#: vehicle classes allowed on motorway lanes
ROAD_CLASSES = (
    "private passenger taxi evehicle delivery truck trailer bus coach motorcycle moped "
    "emergency authority"
)
ACCEL_LANE = 250.0  # m, length of the acceleration lane
MERGE_BEFORE = 350.0  # m, start of the acceleration lane before the recorded segment
RAMP_LENGTH = 300.0  # m (x extent) of the ramp edge

PARAMS = (
    ParamSpec("lanes", int, 3, "lanes per direction", choices=(2, 3)),
    ParamSpec(
        "length", float, 2000.0, "total length of the motorway (m)", minimum=1200.0, maximum=5000.0
    ),
    ParamSpec(
        "median",
        float,
        3.0,
        "width of the central median between the carriageways (m)",
        minimum=0.5,
        maximum=20.0,
    ),
    ParamSpec(
        "speed_limit",
        float,
        33.33,
        "speed limit (m/s); 33.33 = 120 km/h",
        minimum=16.0,
        maximum=50.0,
    ),
    ParamSpec(
        "on_ramp",
        bool,
        False,
        "add an on-ramp merging into the rightmost eastbound lane before the recorded segment",
    ),
    ParamSpec(
        "demand",
        float,
        3000.0,
        "inflow per direction (veh/h)",
        minimum=0.0,
        maximum=6000.0,
        affects_network=False,
    ),
    ParamSpec(
        "truck_share",
        float,
        0.2,
        "share of trucks in the demand (fraction, 0..1)",
        minimum=0.0,
        maximum=1.0,
        affects_network=False,
    ),
    ParamSpec(
        "ramp_demand",
        float,
        300.0,
        "on-ramp inflow (veh/h); used only with on_ramp",
        minimum=0.0,
        maximum=1500.0,
        affects_network=False,
    ),
    ParamSpec(
        "record_length",
        float,
        420.0,
        "length of the recorded segment centred on the road (m)",
        minimum=100.0,
        maximum=1000.0,
        # the on-ramp's merge is placed from the segment (_merge_x)
    ),
    ParamSpec(
        "initial_fill",
        bool,
        True,
        "populate the road at t=0 so it starts near steady state",
        affects_network=False,
    ),
)


def _record_x(p: Mapping[str, object]) -> tuple[float, float]:
    L = float(p["length"])  # type: ignore[arg-type]
    r = float(p["record_length"])  # type: ignore[arg-type]
    return L / 2 - r / 2, L / 2 + r / 2


def check(p: Mapping[str, object]) -> None:
    L = float(p["length"])  # type: ignore[arg-type]
    x0, x1 = _record_x(p)
    if x0 < 300.0:
        raise ScenarioError(
            f"highway: record_length {p['record_length']:g} m too long for length {L:g} m; "
            f"allowed record_length <= length - 600 = {L - 600:g} m"
        )
    if p["on_ramp"] and x0 - MERGE_BEFORE - RAMP_LENGTH < 10.0:
        raise ScenarioError(
            f"highway: on_ramp needs length >= record_length + "
            f"{2 * (MERGE_BEFORE + RAMP_LENGTH) + 20:g} m; got length {L:g} m with "
            f"record_length {p['record_length']:g} m"
        )


def record_area(p: Mapping[str, object]) -> tuple[float, float, float, float]:
    x0, x1 = _record_x(p)
    half = float(p["median"]) / 2 + int(p["lanes"]) * LANE_WIDTH  # type: ignore[arg-type]
    return (x0, x1, -half, half)


def _merge_x(p: Mapping[str, object]) -> tuple[float, float]:
    x0, _ = _record_x(p)
    m0 = x0 - MERGE_BEFORE
    return m0, m0 + ACCEL_LANE


def network(p: Mapping[str, object]) -> NetSource:
    L = float(p["length"])  # type: ignore[arg-type]
    n = int(p["lanes"])  # type: ignore[arg-type]
    ym = float(p["median"]) / 2  # type: ignore[arg-type]
    v = float(p["speed_limit"])  # type: ignore[arg-type]
    w = LANE_WIDTH
    nodes = [
        ("eb_start", 0.0, -ym),
        ("eb_end", L, -ym),
        ("wb_start", L, ym),
        ("wb_end", 0.0, ym),
    ]
    common = f'priority="10" speed="{v:.2f}" width="{w}" type="highway.motorway"'
    ebx = f'allow="{ROAD_CLASSES}"'
    edges = [f'    <edge id="wb" from="wb_start" to="wb_end" numLanes="{n}" {common} {ebx}/>']
    cons: list[str] = []
    if p["on_ramp"]:
        m0, m1 = _merge_x(p)
        nodes += [("eb_merge0", m0, -ym), ("eb_merge1", m1, -ym)]
        # ramp starts below-left and approaches the carriageway at a shallow angle
        y_join = -ym - n * w  # left border of the acceleration lane
        r0 = (m0 - RAMP_LENGTH, y_join - 45.0)
        nodes.append(("ramp_start", *r0))
        shape = []
        for k in range(9):  # smooth s-curve approaching the joining point
            s = k / 8
            x = r0[0] + s * RAMP_LENGTH
            y = r0[1] + (y_join - r0[1]) * (0.5 - 0.5 * math.cos(math.pi * s))
            shape.append(f"{x:.2f},{y:.2f}")
        edges += [
            f'    <edge id="eb_up" from="eb_start" to="eb_merge0" numLanes="{n}" {common} {ebx}/>',
            f'    <edge id="eb_merge" from="eb_merge0" to="eb_merge1" numLanes="{n + 1}" '
            f"{common} {ebx}/>",
            f'    <edge id="eb" from="eb_merge1" to="eb_end" numLanes="{n}" {common} {ebx}/>',
            f'    <edge id="ramp" from="ramp_start" to="eb_merge0" numLanes="1" priority="5" '
            f'speed="{min(v, 22.22):.2f}" width="{w}" type="highway.motorway_link" {ebx} '
            f'shape="{" ".join(shape)}"/>',
        ]
        cons.append('    <connection from="ramp" to="eb_merge" fromLane="0" toLane="0"/>')
        for i in range(n):
            cons.append(
                f'    <connection from="eb_up" to="eb_merge" fromLane="{i}" toLane="{i + 1}"/>'
            )
        # acceleration lane ends: it merges into the rightmost through lane
        cons.append('    <connection from="eb_merge" to="eb" fromLane="0" toLane="0"/>')
        for i in range(n):
            cons.append(
                f'    <connection from="eb_merge" to="eb" fromLane="{i + 1}" toLane="{i}"/>'
            )
    else:
        edges.append(
            f'    <edge id="eb" from="eb_start" to="eb_end" numLanes="{n}" {common} {ebx}/>'
        )
    nod = (
        '<?xml version="1.0" encoding="UTF-8"?>\n<nodes>\n'
        + "".join(
            f'    <node id="{i}" x="{x:.2f}" y="{y:.2f}" type="priority"/>\n' for i, x, y in nodes
        )
        + "</nodes>\n"
    )
    edg = '<?xml version="1.0" encoding="UTF-8"?>\n<edges>\n' + "\n".join(edges) + "\n</edges>\n"
    files = [("plain.nod.xml", nod), ("plain.edg.xml", edg)]
    args = ["--node-files", "plain.nod.xml", "--edge-files", "plain.edg.xml"]
    if cons:
        con = (
            '<?xml version="1.0" encoding="UTF-8"?>\n<connections>\n'
            + "\n".join(cons)
            + "\n</connections>\n"
        )
        files.append(("plain.con.xml", con))
        args += ["--connection-files", "plain.con.xml"]
    args += ["--no-turnarounds", "true", "--junctions.corner-detail", "5"]
    return NetSource(tuple(files), tuple(args))


def _vtypes(p: Mapping[str, object]) -> list[dm.VType]:
    sl = {
        "laneChangeModel": "SL2015",
        "latAlignment": "center",
        "maxSpeedLat": "1.0",
        "lcSublane": "1.0",
    }
    car = dm.car_type("car", "normc(1,0.1,0.2,2)", **sl)
    truck = dm.truck_type(
        "truck",
        "normc(1,0.05,0.5,1.5)",
        25.0,
        14.0,
        **{**sl, "maxSpeedLat": "0.6", "lcSublane": "0.5"},
    )
    return [car, truck]


def sumo_options(p: Mapping[str, object]) -> tuple[str, ...]:
    return ("--lateral-resolution", "0.8")


def demand(p: Mapping[str, object], rng: np.random.Generator, duration: float) -> Demand:
    n = int(p["lanes"])  # type: ignore[arg-type]
    L = float(p["length"])  # type: ignore[arg-type]
    q = float(p["demand"])  # type: ignore[arg-type]
    share = float(p["truck_share"])  # type: ignore[arg-type]
    vlim = float(p["speed_limit"])  # type: ignore[arg-type]
    vtypes = _vtypes(p)
    ramp = bool(p["on_ramp"])
    # lane choice at entry, lane 0 = rightmost: trucks keep right, cars spread
    car_lanes = [0.25, 0.45, 0.30] if n == 3 else [0.45, 0.55]
    truck_lanes = [0.85, 0.15, 0.0] if n == 3 else [0.85, 0.15]

    def kind_lane(r: np.random.Generator) -> tuple[str, int]:
        is_truck = r.random() < share
        lanes = truck_lanes if is_truck else car_lanes
        return ("truck" if is_truck else "car"), int(r.choice(n, p=np.array(lanes) / sum(lanes)))

    eb_route = ["eb_up", "eb_merge", "eb"] if ramp else ["eb"]
    items: list[dm.Vehicle] = []
    # inflow at both carriageway entries (and the ramp)
    streams = [("eb", eb_route, q), ("wb", ["wb"], q)]
    if ramp:
        q_ramp = float(p["ramp_demand"])  # type: ignore[arg-type]
        streams.append(("ramp", ["ramp", "eb_merge", "eb"], q_ramp))
    for name, route, rate in streams:
        for k, t in enumerate(dm.poisson_times(rng, rate, duration)):
            vt, lane = kind_lane(rng)
            if name == "ramp":
                lane = 0
            items.append(dm.Vehicle(float(t), f"{name}.{k}", vt, route, str(lane), "base", "max"))
    if p["initial_fill"] and q > 0:
        # initial population: density = flow / speed, per carriageway
        # (effective mean speed in free flow with Krauss dawdling, measured ~0.8 x desired)
        mean_speed = 0.8 * (vlim * (1 - share) + min(vlim, 25.0) * share)
        dens = q / 3600.0 / mean_speed  # veh/m over the carriageway
        if ramp:
            m0, m1 = _merge_x(p)
            segs_eb = [
                ("eb_up", 0.0, m0, 0, eb_route),
                ("eb_merge", m0, m1, 1, eb_route[1:]),
                ("eb", m1, L, 0, ["eb"]),
            ]
        else:
            segs_eb = [("eb", 0.0, L, 0, ["eb"])]
        for name, segs in (("eb", segs_eb), ("wb", [("wb", 0.0, L, 0, ["wb"])])):
            count = int(rng.poisson(dens * L))
            placed: dict[int, list[float]] = {i: [] for i in range(n)}
            cand = []
            for _ in range(count):
                vt, lane = kind_lane(rng)
                x = float(rng.uniform(40.0, L - 40.0))
                cand.append((x, vt, lane))
            cand.sort()
            k = 0
            fill: list[dm.Vehicle] = []
            for x, vt, lane in cand:
                # keep a safe time gap to the vehicle placed behind on the same lane
                if placed[lane] and x - placed[lane][-1] < 35.0:
                    continue
                seg = next((s for s in segs if s[1] + 15.0 <= x <= s[2] - 15.0), None)
                if seg is None:
                    continue
                placed[lane].append(x)
                edge, x0, _x1, shift, route = seg
                pos = x - x0
                fill.append(
                    dm.Vehicle(
                        0.0, f"{name}.init{k}", vt, route, str(lane + shift), f"{pos:.2f}", "max"
                    )
                )
                k += 1
            # Insert front to back: each vehicle then only has a leader, and
            # "max" speed adapts to it. Back to front, a new vehicle ahead of
            # one already moving fails the follower's safety check and waits.
            items.extend(reversed(fill))
    header = f"highway demand: {q:g} veh/h per direction, truck share {share:g}"
    return Demand(dm.vtypes_file(vtypes), dm.routes_file(items, header))


FAMILY = ScenarioFamily(
    name="highway",
    description="highD-like straight motorway, both directions on separated carriageways, "
    "cars and trucks, sublane model; optional on-ramp",
    params=PARAMS,
    network=network,
    demand=demand,
    sumo_options=sumo_options,
    record_area=record_area,
    check=check,
)
