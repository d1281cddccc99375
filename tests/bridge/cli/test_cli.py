"""Bad input: one line on stderr, exit code 2, nothing written."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import risknet

from bridge.benchmarks.sumo import HIGHWAY_400, param_args


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "motorway"], "unknown scenario"),
        (["run", "highway", "--param", "lane=2"], "unknown parameter"),
        (["run", "highway", "--param", "lanes=7"], "lanes"),
        (["run", "highway", "--param", "lanes"], "KEY=VALUE"),
        (["run", "highway", "--duration", "-5"], "duration"),
        (["run", "highway", "--duration", "nan"], "duration"),
        # refused before any demand is drawn (it would be ~10^9 vehicles)
        (["run", "highway", "--duration", "1e9"], "expected simulated seconds in (0, 86400]"),
        (["run", "highway", "--step-length", "0"], "step length"),
        (["run", "highway", "--seed", "x"], "--seed"),
        (["run", "highway", "--run-id", "a/b"], "run id 'a/b': use 1-128 letters"),
        (["run", "highway", "--run-id", "r*"], "run id 'r*'"),
        (["run", "highway", "--run-id", ".hidden"], "run id '.hidden'"),
        # hive partitioning would read run=007 as the integer 7
        (["run", "highway", "--run-id", "007"], "not a number, a boolean or a date"),
        (["run", "highway", "--run-id", "1e3"], "not a number, a boolean or a date"),
        (["run", "highway", "--run-id", "1.5"], "not a number, a boolean or a date"),
        (["run", "highway", "--run-id", "2026-01-15"], "not a number, a boolean or a date"),
        (["run", "highway", "--run-id", "0x1A"], "not a number, a boolean or a date"),
        # the demo runs every family at its defaults: it has no --param (its help listed it)
        (["demo", "--param", "lanes=2"], "unrecognized arguments: --param"),
        (["run", "highway", "--run-id", "True"], "not a number, a boolean or a date"),
        # SUMO's --seed is a C int: refused before the build, not by SUMO mid-header
        (["run", "highway", "--seed", "99999999999"], "bad seed 99999999999"),
        (["run"], "scenario"),
        (["bogus"], "invalid choice"),
    ],
)
def test_bad_input(tmp_path, args, message):
    out = tmp_path / "out"
    proc = (
        risknet(*args, "--out", out, check=False)
        if args[0] == "run" and len(args) > 1
        else risknet(*args, check=False)
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert message in lines[0] and lines[0].startswith("risknet: error:")
    assert not out.exists()


@pytest.mark.parametrize(
    "args",
    [
        ["run", "intersection", "--duration", "1"],
        ["campaign", "examples/demo-campaign.toml"],
        ["report", "."],
    ],
    ids=["run", "campaign", "report"],
)
def test_an_empty_out_is_refused_not_taken_for_the_current_folder(tmp_path, args):
    # (an unset shell variable, --out "$OUT": Path("") is the current folder)
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args, "--out", ""],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == (
        "risknet: error: --out: an empty path (an unset variable?); name a folder or file"
    )
    assert list(tmp_path.iterdir()) == []


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.sumo
def test_a_run_id_already_stored_is_refused_and_the_run_kept(tmp_path):
    out = tmp_path / "out"
    risknet("run", "intersection", "--duration", "1", "--run-id", "r1", "--no-zenoh",
            "--no-progress", "--out", out)  # fmt: skip
    before = _files(out)
    assert any(p.parts[:2] == ("_inputs", "r1") for p in before)
    # another family, same id: its inputs and runs row would replace the stored run's
    proc = risknet("run", "highway", "--duration", "1", "--run-id", "r1", "--no-zenoh",
                   "--out", out, check=False)  # fmt: skip
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "run r1 already has data under" in proc.stderr
    assert _files(out) == before


def test_a_runs_file_that_cannot_be_read_is_refused_before_anything_is_written(tmp_path):
    # the run would fail at its first row, with SUMO started and its inputs built
    out = tmp_path / "out"
    out.mkdir()
    (out / "runs.parquet").write_bytes(b"not parquet")
    proc = risknet("run", "intersection", "--duration", "1", "--no-zenoh", "--out", out,
                   check=False)  # fmt: skip
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "runs.parquet: cannot read it" in proc.stderr
    assert _files(out) == {Path("runs.parquet"): b"not parquet"}


def test_the_library_refuses_a_stored_run_id_before_writing(tmp_path):
    from bridge.sim.run import execute_run
    from bridge.sim.spec import RunSpec

    inputs = tmp_path / "_inputs" / "r1"
    inputs.mkdir(parents=True)
    (inputs / "routes.rou.xml").write_text("<routes/>")
    spec = RunSpec("intersection", duration=1.0, out=tmp_path, run_id="r1")
    with pytest.raises(FileExistsError, match="run r1 already has data under"):
        execute_run(spec)  # refused before SUMO starts: safe in this process
    assert [p.name for p in tmp_path.rglob("*")] == ["_inputs", "r1", "routes.rou.xml"]
    assert (inputs / "routes.rou.xml").read_text() == "<routes/>"


def test_unwritable_out(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    proc = risknet("run", "highway", "--out", blocker / "sub", check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "not a folder" in proc.stderr
    proc = risknet("run", "highway", "--out", "/proc/risknet-out", check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "cannot write" in proc.stderr


def test_bad_engine_config(tmp_path):
    cfg = tmp_path / "engine.toml"
    cfg.write_text("[field]\nbeta = -3\n")
    proc = risknet("run", "highway", "--config", cfg, "--out", tmp_path / "o", check=False)
    assert proc.returncode == 2 and "beta" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    cfg.write_text("[field\n")
    proc = risknet("run", "highway", "--config", cfg, "--out", tmp_path / "o", check=False)
    assert proc.returncode == 2 and "TOML" in proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.sumo
def test_option_sumo_rejects(tmp_path):
    out = tmp_path / "out"
    proc = risknet(
        "run",
        "highway",
        "--out",
        out,
        "--no-progress",
        "--sumo-args",
        "--no-such-option 1",
        check=False,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no-such-option" in lines[0], proc.stderr
    assert not out.exists()


def test_scenarios_lists_families_with_defaults():
    proc = risknet("scenarios")
    for family in ("highway", "intersection", "roundabout", "city"):
        assert family in proc.stdout
    import json

    listing = json.loads(risknet("scenarios", "--json").stdout)
    assert listing["highway"]["params"]["lanes"]["default"] in (2, 3)
    assert "radius" in listing["roundabout"]["params"]
    assert listing["city"]["params"]["demand"]["maximum"] == 40_000
    assert set(listing["city"]["events"]) == {
        "failed_yield",
        "red_light_run",
        "pedestrian_emergence",
    }


def test_measures_lists_units_directions_and_parameters():
    import json

    listing = json.loads(risknet("measures", "--json").stdout)
    columns = listing["columns"]
    for name in ("field", "ttc", "ttc_2d", "thw", "drac", "rss_lon_margin", "drf"):
        assert columns[name]["unit"]
    assert columns["ttc"]["higher_is_riskier"] is False
    assert columns["field"]["higher_is_riskier"] is True
    assert listing["parameters"]["rss"]["response_time_s"] == 1.0
    assert "ttc_2d" in risknet("measures").stdout


@pytest.mark.parametrize(
    "override, message",
    [
        ("rss.bogus=1", "unknown key"),
        ("nope.x=1", "unknown section"),
        ("beta=1", "SECTION.KEY"),
        ("field.angle=sideways", "angle"),
        ("drf.t_la_s=-1", "t_la_s"),
        # the key, the value and the type expected, like --param
        ("field.beta=abc", "field.beta: bad value 'abc'; expected a finite number"),
        ("field.beta=true", "field.beta: bad value True; expected a finite number"),
        ("field.angle=3", "field.angle: bad value 3; expected a string"),
        ('field.k_by_kind={car="x"}', "field.k_by_kind.car: bad value 'x'"),
        ("neighbors.radius_m=inf", "neighbors.radius_m: bad value inf"),
    ],
)
def test_bad_set_override(tmp_path, override, message):
    proc = risknet("run", "highway", "--set", override, "--out", tmp_path / "o", check=False)
    assert proc.returncode == 2 and message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.sumo
@pytest.mark.parametrize("swig_step", [False, True])
def test_profile_shows_where_the_time_went(tmp_path, swig_step):
    # the e2e highway: SUMO's steps (~15 ms) are far above the second thread's
    # threshold (bridge/sim/finisher.py); the default highway's early ones are near it
    proc = risknet("run", "highway", "--duration", 5, "--out", tmp_path / "d", "--no-progress",
                   "--no-zenoh", "--profile", *param_args(HIGHWAY_400),
                   env={"RISKNET_SWIG_STEP": "1" if swig_step else "0"})  # fmt: skip
    out = proc.stdout
    for phase in ("sumo", "state", "engine", "ParquetSink", "after the last step"):
        assert phase in out, out
    rows = dict(re.findall(r"│ ([A-Za-z (),.0-9]+?) +│ +[0-9.]+ │ +([0-9.]+)% │", out))
    serial = {name: float(v) for name, v in rows.items() if "(2nd thread)" not in name}
    # the stepping thread's rows add up to the wall time less what came after the last step
    assert 75.0 <= sum(serial.values()) <= 100.5, rows
    if swig_step:  # everything on one thread, as before SUMO's step released the GIL
        assert len(rows) == 7 and len(serial) == 7, rows
    else:  # no events: scoring, sinks and the tally run on the second thread
        background = {"engine", "hooks", "bookkeeping", "ParquetSink"}
        assert {f"{name} (2nd thread)" for name in background} <= rows.keys(), rows
        assert "waiting for the finisher" in serial, rows


def test_building_the_parser_leaves_the_dashboards_server_libraries_unloaded():
    # every command builds the whole parser; asyncio alone was ~30 ms of a run's start
    code = (
        "import sys; from bridge.cli import build_parser; build_parser(); "
        "print(sorted(m for m in sys.modules"
        " if m == 'asyncio' or m.startswith('bridge.dashboard')))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
