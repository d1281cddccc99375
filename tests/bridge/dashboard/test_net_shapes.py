"""Lane and junction shapes from a SUMO net file, and the bad files."""

from __future__ import annotations

import pytest

from bridge.sim.network import NetworkError, net_shapes

NET = """<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20">
    <location netOffset="0.00,0.00" convBoundary="0,0,100,0"/>
    <edge id=":J_0" function="internal">
        <lane id=":J_0_0" index="0" speed="10" length="5" width="3.00" shape="95,0 100,0"/>
    </edge>
    <edge id="e1" from="A" to="J">
        <lane id="e1_0" index="0" length="95" width="3.50" shape="0.004,-1.75 95,-1.75"/>
        <lane id="e1_1" index="1" allow="pedestrian" speed="1" length="95" shape="0,1 95,1"/>
    </edge>
    <junction id="J" type="priority" x="100" y="0" shape="95,-3.5 105,-3.5 105,3.5 95,3.5"/>
    <junction id=":J_0_0" type="internal" x="0" y="0" shape="1,1 2,2 3,3"/>
    <junction id="A" type="dead_end" x="0" y="0" shape="0,-3.5 0,0"/>
</net>
"""


def test_net_shapes_reads_lanes_and_junction_areas(tmp_path):
    path = tmp_path / "net.net.xml"
    path.write_text(NET)
    shapes = net_shapes(path)
    lanes = {lane["id"]: lane for lane in shapes["lanes"]}
    assert lanes["e1_0"] == {
        "id": "e1_0", "edge": "e1", "function": "", "width": 3.5, "sidewalk": False,
        "shape": [0.0, -1.75, 95.0, -1.75],  # rounded to 1 cm
    }  # fmt: skip
    assert lanes["e1_1"]["sidewalk"] and lanes["e1_1"]["width"] == 3.2  # SUMO's default
    assert lanes[":J_0_0"]["function"] == "internal"
    # the junction's polygon; internal junctions and a dead end's line are left out
    assert [j["id"] for j in shapes["junctions"]] == ["J"]
    assert shapes["junctions"][0]["shape"] == [95, -3.5, 105, -3.5, 105, 3.5, 95, 3.5]
    # every shape, widened by half the widest lane (3.5 m)
    assert shapes["bounds"] == [-1.75, -5.25, 106.75, 5.25]


@pytest.mark.parametrize(
    "text, problem",
    [
        ("<net><edge id='e'></net>", "not a readable SUMO network"),
        ("<net></net>", "no lanes"),
        ("<net><edge id='e'><lane id='l' shape='1,x 2,3'/></edge></net>", "bad shape"),
    ],
)
def test_bad_net_files_are_refused_with_the_reason(tmp_path, text, problem):
    path = tmp_path / "bad.net.xml"
    path.write_text(text)
    with pytest.raises(NetworkError, match=problem):
        net_shapes(path)
    with pytest.raises(NetworkError, match="not a readable"):
        net_shapes(tmp_path / "missing.net.xml")
