"""Edges to (junction, arm) for the junction events: the intersection and the city."""

from __future__ import annotations

from bridge.events.approaches import Approaches
from sumo_scenarios import resolve_params
from sumo_scenarios.city import layout


def test_intersection_has_one_junction_with_its_arms():
    t_junction = Approaches("intersection", resolve_params("intersection", {"arms": 3}))
    assert t_junction.control == {"C": "priority"}
    assert t_junction.in_edges() == ["W_in", "E_in", "N_in"]
    assert t_junction.arm_in("N_in") == ("C", "N") and t_junction.arm_out("E_out") == ("C", "E")
    assert t_junction.arm_in("S_in") is None  # a T-junction has no south arm


def test_city_maps_every_grid_junction_but_the_roundabouts():
    params = resolve_params("city", {"size": 3, "signal_share": 0.5, "roundabout_share": 0.25})
    appr = Approaches("city", params)
    ctl = layout(params)
    assert sorted(appr.control.values()) == sorted(c for c in ctl.values() if c != "roundabout")
    signal = next(f"J{i}_{j}" for (i, j), c in ctl.items() if c == "signal")
    i, j = (int(v) for v in signal[1:].split("_"))
    # the edge from the west neighbour (or the fringe) enters on the west arm
    west_in = f"e{i - 1}_{j}_E" if i > 0 else f"f{i}_{j}_W"
    assert appr.arm_in(west_in) == (signal, "W")
    assert appr.arm_out(f"e{i}_{j}_N") == (signal, "N")
    assert west_in in appr.in_edges(("signal",))
    assert len(appr.in_edges()) == 4 * len(appr.control)
    assert appr.arm_in("r1_1_EN") is None  # ring edges belong to no arm
