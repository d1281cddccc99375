"""Tests for sumo_scenarios: parameters, seeded demand, network cache."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import sumo_scenarios as sc
from sumo_scenarios import netbuild

FAMS = ("highway", "intersection", "roundabout", "city")


def test_families_and_specs():
    assert set(sc.FAMILIES) == set(FAMS)
    for fam in sc.FAMILIES.values():
        names = [p.name for p in fam.params]
        assert len(names) == len(set(names))
        assert "demand" in names
        assert not fam.param("demand").affects_network
        for p in fam.params:
            assert p.help
            # every default is valid for its own spec
            assert p.coerce(fam.name, p.default) == p.default


def test_resolve_defaults_and_parsing():
    p = sc.resolve_params("highway", {"lanes": "2", "on_ramp": "true", "truck_share": "0.15"})
    assert p["lanes"] == 2 and p["on_ramp"] is True and p["truck_share"] == pytest.approx(0.15)
    assert sc.resolve_params("highway", None)["lanes"] == 3
    assert sc.resolve_params("intersection", {"control": "signal"})["control"] == "signal"
    assert sc.resolve_params("roundabout", {"radius": 30})["radius"] == 30.0


@pytest.mark.parametrize(
    "family, overrides, needle",
    [
        ("motorway", {}, "unknown scenario family"),
        ("highway", {"lane": 3}, "unknown parameter 'lane'"),
        ("highway", {"lanes": 4}, "one of 2, 3"),
        ("highway", {"truck_share": 1.5}, "[0, 1]"),
        ("roundabout", {"radius": 5}, "[10, 60]"),
        ("highway", {"lanes": "three"}, "bad value"),
        ("highway", {"lanes": 2.5}, "bad value"),
        ("highway", {"on_ramp": "maybe"}, "true or false"),
        ("intersection", {"control": "roundabout"}, "'priority', 'signal'"),
        ("intersection", {"demand": "nan"}, "bad value"),
    ],
)
def test_resolve_errors(family, overrides, needle):
    with pytest.raises(sc.ScenarioError) as ei:
        sc.resolve_params(family, overrides)
    msg = str(ei.value)
    assert needle in msg and "\n" not in msg
    assert isinstance(ei.value, ValueError)


def test_build_bad_duration(tmp_path):
    with pytest.raises(sc.ScenarioError):
        sc.build("highway", None, 1, 0, tmp_path / "o", cache_dir=tmp_path / "c")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.mark.parametrize("family", FAMS)
def test_build_seeded_and_cached(family, cache, tmp_path):
    runs0 = netbuild.NETCONVERT_RUNS
    b1 = sc.build(family, None, 7, 120, tmp_path / "a", cache_dir=cache)
    assert Path(b1.net_file).is_file()
    assert Path(b1.net_file).parent.parent == cache / "nets"
    for f in b1.route_files + b1.additional_files:
        assert Path(f).is_file()
    mtime = os.stat(b1.net_file).st_mtime_ns
    runs1 = netbuild.NETCONVERT_RUNS
    assert runs1 <= runs0 + 1

    # same seed -> identical bytes; network reused (no netconvert, same file)
    b2 = sc.build(family, None, 7, 120, tmp_path / "b", cache_dir=cache)
    assert netbuild.NETCONVERT_RUNS == runs1
    assert b2.net_file == b1.net_file and b2.net_hash == b1.net_hash
    assert os.stat(b2.net_file).st_mtime_ns == mtime
    for f1, f2 in zip(
        b1.route_files + b1.additional_files, b2.route_files + b2.additional_files, strict=True
    ):
        assert Path(f1).read_bytes() == Path(f2).read_bytes()

    # different seed -> different demand, same network
    b3 = sc.build(family, None, 8, 120, tmp_path / "c", cache_dir=cache)
    assert netbuild.NETCONVERT_RUNS == runs1
    assert Path(b3.route_files[0]).read_bytes() != Path(b1.route_files[0]).read_bytes()

    # a demand-only parameter does not change the network
    b4 = sc.build(family, {"demand": 100}, 7, 120, tmp_path / "d", cache_dir=cache)
    assert b4.net_hash == b1.net_hash and netbuild.NETCONVERT_RUNS == runs1


def test_network_param_changes_hash(cache, tmp_path):
    a = sc.build("roundabout", {"radius": 20}, 1, 60, tmp_path / "a", cache_dir=cache)
    b = sc.build("roundabout", {"radius": 30}, 1, 60, tmp_path / "b", cache_dir=cache)
    assert a.net_hash != b.net_hash and a.net_file != b.net_file


def test_family_metadata(cache, tmp_path):
    hw = sc.build("highway", None, 1, 60, tmp_path / "h", cache_dir=cache)
    assert hw.sumo_options[:2] == ("--lateral-resolution", "0.8")
    x0, x1, y0, y1 = hw.record_area
    assert x1 - x0 >= 420 and x0 > 300 and x1 < 2000 - 300 and y0 < 0 < y1
    inter = sc.build("intersection", None, 1, 60, tmp_path / "i", cache_dir=cache)
    assert inter.record_area is None
    routes = Path(inter.route_files[0]).read_text()
    assert "<person " in routes and 'type="bicycle"' in routes
    net = Path(inter.net_file).read_text()
    assert 'function="crossing"' in net and 'function="walkingarea"' in net
    rb = sc.build("roundabout", None, 1, 60, tmp_path / "r", cache_dir=cache)
    assert "<roundabout " in Path(rb.net_file).read_text()


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("RISKNET_CACHE", str(tmp_path))
    assert sc.default_cache_dir() == tmp_path
    monkeypatch.delenv("RISKNET_CACHE")
    assert sc.default_cache_dir() == Path.home() / ".cache" / "risknet"


_RUN = textwrap.dedent(
    """
    import os, sys
    import sumo, libsumo
    import sumo_scenarios as sc
    fam, out, cache = sys.argv[1:4]
    b = sc.build(fam, None, 1, 60, out, cache_dir=cache)
    cmd = [os.path.join(sumo.SUMO_HOME, "bin", "sumo"), *b.sumo_args(), "--step-length", "0.1",
           "--no-step-log", "true", "--collision.action", "warn", "--seed", "1"]
    libsumo.start(cmd)
    seen, persons, tele = set(), 0, 0
    for _ in range(100):
        libsumo.simulationStep()
        tele += libsumo.simulation.getStartingTeleportNumber()
        seen.update(libsumo.vehicle.getVehicleClass(v) for v in libsumo.vehicle.getIDList())
        persons = max(persons, len(libsumo.person.getIDList()))
    n = len(libsumo.vehicle.getIDList())
    libsumo.close()
    print("RESULT", n, persons, tele, ",".join(sorted(seen)))
    """
)


@pytest.mark.sumo
@pytest.mark.parametrize("family", FAMS)
def test_sumo_runs_10s(family, cache, tmp_path):
    pytest.importorskip("libsumo")
    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [sys.executable, "-c", _RUN, family, str(tmp_path), str(cache)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT"))
    _, n, persons, tele, classes = line.split()
    assert int(n) > 0 and int(tele) == 0
    if family == "highway":
        assert "truck" in classes.split(",") and int(n) > 50
    if family == "intersection":
        assert int(persons) > 0 and "bicycle" in classes.split(",")
    if family == "city":
        # 150 road users asked for at once: the fill gets most of them in within 10 s
        assert int(n) >= 100 and int(persons) > 0 and "bicycle" in classes.split(",")
