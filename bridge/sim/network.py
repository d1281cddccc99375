"""The road a run drives on, as shapes to draw: lanes and junction areas of a SUMO net.

Read from the ``.net.xml`` that the run loaded (``BuiltScenario.net_file``), in
the net's own coordinates, which are the coordinates of every agent in a Frame
(libsumo reports positions after the net's offset is applied), so a viewer
draws agents over lanes without any transformation.

The result is a JSON-ready dict (:func:`net_shapes`): what a run answers on
``risknet/<run>/network`` (``bridge.live.network``) and what the dashboard
draws for a stored run.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

#: format of the payload; bump when its meaning changes
NETWORK_SCHEMA = 1


class NetworkError(ValueError):
    """The file is not a readable SUMO network."""


def _points(text: str | None, where: str) -> list[float]:
    """SUMO's ``"x,y x,y ..."`` as a flat ``[x0, y0, x1, y1, ...]`` rounded to 1 cm."""
    if not text:
        return []
    flat: list[float] = []
    try:
        for point in text.split():
            x, y = point.split(",")[:2]
            flat += [round(float(x), 2), round(float(y), 2)]
    except ValueError:
        raise NetworkError(f"{where}: bad shape {text[:60]!r}") from None
    return flat


def _lane(element: ET.Element, edge_id: str, function: str) -> dict:
    lane_id = element.get("id", "")
    allow = element.get("allow", "")
    return {
        "id": lane_id,
        "edge": edge_id,
        # "" (a road), "internal" (inside a junction), "crossing", "walkingarea"
        "function": function,
        "width": float(element.get("width", "3.2")),  # SUMO's default lane width [m]
        "sidewalk": allow == "pedestrian",
        "shape": _points(element.get("shape"), f"lane {lane_id}"),
    }


def net_shapes(net_file: str | Path) -> dict:
    """Lanes and junction areas of the SUMO net ``net_file``.

    ``lanes``: ``id, edge, function, width`` [m], ``sidewalk`` and ``shape`` (the
    centre line, flat x/y pairs [m]; a walking area's outline); ``junctions``:
    ``id, type`` and ``shape`` (the outline polygon); ``bounds``: ``[xmin, ymin,
    xmax, ymax]`` of every shape, widened by half a lane width.
    """
    path = Path(net_file)
    lanes: list[dict] = []
    junctions: list[dict] = []
    edge_id, function = "", ""
    try:
        for event, element in ET.iterparse(path, events=("start", "end")):
            tag = element.tag
            if event == "start":
                if tag == "edge":
                    edge_id, function = element.get("id", ""), element.get("function", "")
                continue
            if tag == "lane":
                lanes.append(_lane(element, edge_id, function))
            elif tag == "junction" and element.get("type") != "internal":
                shape = _points(element.get("shape"), f"junction {element.get('id')}")
                if len(shape) >= 6:  # a polygon: dead ends have a two-point line
                    junctions.append(
                        {"id": element.get("id", ""), "type": element.get("type", ""),
                         "shape": shape}
                    )  # fmt: skip
            if tag in ("edge", "junction"):
                element.clear()  # keep memory flat on large nets
    except (ET.ParseError, OSError) as exc:
        raise NetworkError(f"{path}: not a readable SUMO network ({exc})") from None
    if not lanes:
        raise NetworkError(f"{path}: no lanes (is it a SUMO .net.xml?)")
    return {
        "schema": NETWORK_SCHEMA,
        "net_file": path.name,
        "bounds": _bounds(lanes, junctions),
        "lanes": lanes,
        "junctions": junctions,
    }


def _bounds(lanes: list[dict], junctions: list[dict]) -> list[float]:
    xs, ys, margin = [], [], 0.0
    for item in (*lanes, *junctions):
        xs += item["shape"][0::2]
        ys += item["shape"][1::2]
        margin = max(margin, 0.5 * item.get("width", 0.0))
    return [min(xs) - margin, min(ys) - margin, max(xs) + margin, max(ys) + margin]


def network_sink_factory(bus):
    """A sink factory for :func:`bridge.sim.run.execute_run`: the run answers
    ``risknet/<run>/network`` on ``bus`` with the shapes of the net it loaded."""
    from bridge.live.network import NetworkQueryable

    def factory(context) -> NetworkQueryable:
        return NetworkQueryable(bus.session, context.run_id, net_shapes(context.built.net_file))

    return factory
