"""The city family: layout, edge naming, routes, capacity checks (hand-computed)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import sumo_scenarios as sc
from sumo_scenarios import city


def _params(**kw):
    return sc.resolve_params("city", kw)


def test_layout_counts_and_seed():
    p = _params(size=4, signal_share=0.5, roundabout_share=0.25)
    ctl = city.layout(p)
    assert len(ctl) == 16
    kinds = sorted(ctl.values())
    assert kinds.count("roundabout") == 4 and kinds.count("signal") == 8
    assert kinds.count("priority") == 4
    assert city.layout(p) == ctl  # the same seed, the same layout
    assert city.layout({**p, "layout_seed": 1}) != ctl


def test_lane_km_by_hand():
    # 2 x 2 grid, 100 m blocks: 4 links both ways (800 m) + 8 stubs of 50 m both ways
    # (800 m), 2 lanes each: 3.2 lane-km
    assert city.lane_km(_params(size=2, block_length=100, lanes=2, demand=0)) == pytest.approx(3.2)


def test_edge_arms_and_in_edges():
    assert city.edge_arms("e1_2_E") == (("J1_2", "E"), ("J2_2", "W"))
    assert city.edge_arms("f0_3_W") == (None, ("J0_3", "W"))
    assert city.edge_arms("r1_1_EN") == (None, None)
    assert city.in_edges(_params(size=3), 0, 1) == {
        "E": "e1_1_W",
        "N": "e0_2_S",
        "W": "f0_1_W",
        "S": "e0_0_N",
    }


def test_route_l_shape_and_u_turn():
    p = _params(size=3, signal_share=0.0, roundabout_share=0.0)
    ctl = city.layout(p)
    # enters (0,0) from the west fringe, leaves (2,1) northwards: E, E, N, then N
    assert city._route(p, ctl, "f0_0_W", "e2_1_N", x_first=True) == [
        "f0_0_W",
        "e0_0_E",
        "e1_0_E",
        "e2_0_N",
        "e2_1_N",
    ]
    assert city._route(p, ctl, "f0_0_W", "e2_1_N", x_first=False) == [
        "f0_0_W",
        "e0_0_N",
        "e0_1_E",
        "e1_1_E",
        "e2_1_N",
    ]
    # coming from (1,0) westwards into (0,0), leaving (0,0) eastwards is a U-turn
    assert city._route(p, ctl, "e1_0_W", "e0_0_E", x_first=True) is None
    assert city._route(p, ctl, "e1_0_W", "e0_0_E", x_first=False) is None


def test_route_through_roundabout_counter_clockwise():
    p = _params(size=2, signal_share=0.0, roundabout_share=1.0, demand=0)
    ctl = city.layout(p)
    # a left turn (from the west arm to the north arm) goes three quarters round
    route = city._route(p, ctl, "f0_0_W", "e0_0_N", x_first=True)
    assert route == ["f0_0_W", "r0_0_WS", "r0_0_SE", "r0_0_EN", "e0_0_N"]


@pytest.mark.parametrize(
    "overrides, needle",
    [
        ({"signal_share": 0.7, "roundabout_share": 0.5}, "at most 1"),
        ({"size": 2, "block_length": 100, "demand": 200}, "at most 128"),
        ({"size": 1}, "[2, 24]"),
    ],
)
def test_bad_params(overrides, needle):
    with pytest.raises(sc.ScenarioError) as ei:
        sc.resolve_params("city", overrides)
    assert needle in str(ei.value) and "\n" not in str(ei.value)


def test_ten_thousand_vehicles_at_once():
    p = _params(size=16, block_length=200, demand=10_000, pedestrians=False)
    dem = city.demand(p, np.random.default_rng(3), 30.0)
    departs = [float(x) for x in re.findall(r'<vehicle [^>]*depart="([0-9.]+)"', dem.routes_xml)]
    assert sum(t < 1.0 for t in departs) == 10_000  # all in the network from the start
    assert len(departs) > 10_000  # and more arrive as the first ones leave
    assert city.demand(p, np.random.default_rng(3), 30.0).routes_xml == dem.routes_xml


def test_network_has_controls_and_crossings(tmp_path):
    built = sc.build("city", {"size": 3}, 1, 10, tmp_path / "o", cache_dir=tmp_path / "c")
    net = Path(built.net_file).read_text()
    ctl = city.layout(built.params)
    signals = [k for k, c in ctl.items() if c == "signal"]
    assert signals and all(f'<tlLogic id="J{i}_{j}"' in net for i, j in signals)
    assert net.count("<roundabout ") == list(ctl.values()).count("roundabout")
    assert 'function="crossing"' in net and 'function="walkingarea"' in net
    routes = Path(built.route_files[0]).read_text()
    assert "<person " in routes and 'type="bicycle"' in routes
