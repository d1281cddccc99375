"""Campaigns: the TOML file, resumable runs on real worker processes, SIGKILL, Ray."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from bridge.campaign.spec import CampaignError, load_campaign
from bridge.cli import main
from tests.helpers import SUMO_FAILS_AT_3S, read_table, risknet, run_python

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "demo-campaign.toml"

# Four short highway runs: 2 seeds x (no event, a hard brake), 10 simulated s, light demand.
FOUR_RUNS = """\
name = "t4"
duration = 10
seeds = [1, 2]

[[matrix]]
scenario = "highway"
params = { demand = 1500 }
events = [[], ["hard_brake"]]
"""


def _write(tmp_path, text, name="c.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _rows(root):
    return {r["run_id"]: r for r in pq.read_table(root / "runs.parquet").to_pylist()}


# -- the file -----------------------------------------------------------------------------
def test_example_expands_to_the_matrix():
    campaign = load_campaign(EXAMPLE)
    assert campaign.name == "demo"
    # highway: 4 event lists x 3 seeds; roundabout: 2 x 3
    assert len(campaign.runs) == 18
    by_family = {}
    for run in campaign.runs:
        by_family.setdefault(run.scenario, []).append(run)
        assert run.duration == 120.0
        assert run.run_id.startswith(f"{run.scenario}-s{run.seed}-")
    assert len(by_family["highway"]) == 12 and len(by_family["roundabout"]) == 6
    assert {r.params["lanes"] for r in by_family["highway"]} == {3}
    kinds = {tuple(e.kind for e in r.events) for r in by_family["highway"]}
    assert kinds == {(), ("cut_in",), ("rear_cut_in",), ("hard_brake",)}
    assert len({r.run_id for r in campaign.runs}) == 18
    # deterministic ids: the same file gives the same runs (resume depends on it)
    assert [r.run_id for r in load_campaign(EXAMPLE).runs] == [r.run_id for r in campaign.runs]


def test_param_lists_sweep_and_ids_follow_the_inputs(tmp_path):
    text = (
        'name = "sweep"\nduration = 30\nseeds = { start = 5, count = 2 }\n\n'
        '[[matrix]]\nscenario = "highway"\nparams = { lanes = [2, 3], demand = 1200 }\n'
        'events = [[], ["cut_in:gap=4", { kind = "hard_brake", decel = 6.0 }]]\n'
    )
    runs = load_campaign(_write(tmp_path, text)).runs
    assert len(runs) == 2 * 2 * 2
    assert {(r.params["lanes"], r.seed) for r in runs} == {(2, 5), (2, 6), (3, 5), (3, 6)}
    with_events = [r for r in runs if r.events]
    assert {e.kind for r in with_events for e in r.events} == {"cut_in", "hard_brake"}
    assert all(dict(r.events[0].params)["gap"] == 4.0 for r in with_events)
    assert all(dict(r.events[1].params)["decel"] == 6.0 for r in with_events)
    # another campaign name or duration gives other ids
    longer = text.replace("duration = 30", "duration = 31")
    other = load_campaign(_write(tmp_path, longer, "o.toml"))
    assert not {r.run_id for r in runs} & {r.run_id for r in other.runs}


def test_matrix_points_that_are_one_run_are_run_once_and_the_plan_says_so(tmp_path, capsys):
    text = (
        'name = "dup"\nduration = 10\nseeds = [1]\n[[matrix]]\nscenario = "highway"\n'
        'params = { lanes = [3, 3] }\nevents = [[], [], ["cut_in"], ["cut_in:gap=5"]]\n'
        '[[matrix]]\nscenario = "highway"\n'
    )  # 2 x 4 + 1 = 9 points: lanes=3 is the default, gap=5 the cut-in's default
    path = _write(tmp_path, text)
    campaign = load_campaign(path)
    assert len(campaign.runs) == 2 and campaign.duplicates == 7
    assert main(["campaign", str(path), "--out", str(tmp_path / "d"), "--dry-run"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "2 to run, 0 already completed" in out
    assert "(7 matrix points gave the same run as another" in out


def test_a_sweep_checks_parameters_together_per_combination(tmp_path):
    """signal_share = 0.9 is refused beside the default roundabout_share 0.2 (their sum
    must stay <= 1), but not beside 0.1: values are checked alone, then per combination."""
    text = (
        'name = "mix"\nduration = 30\nseeds = [1]\n\n[[matrix]]\nscenario = "city"\n'
        "params = { signal_share = [0.5, 0.9], roundabout_share = 0.1 }\n"
    )
    runs = load_campaign(_write(tmp_path, text)).runs
    assert sorted(r.params["signal_share"] for r in runs) == [0.5, 0.9]
    bad = text.replace("roundabout_share = 0.1", "roundabout_share = 0.2")
    refused = r"matrix\[0\]\.params: city: signal_share \+ roundabout"
    with pytest.raises(CampaignError, match=refused):
        load_campaign(_write(tmp_path, bad, "bad.toml"))


BAD = [
    # (file text, line, text expected in the message)
    ('name = "x"\nseeds = 1 2\n[[matrix]]\n', 2, "not valid TOML"),
    ('name = "x"\nseeds = [1]\nseed = 3\n[[matrix]]\nscenario = "highway"\n', 3, "seed: unknown"),
    ('name = "x"\nduration = "9"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\n', 2, "duration"),
    (
        'name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\nduration = 1e9\n',
        5,
        "matrix[0].duration: expected simulated seconds in (0, 86400]",
    ),
    ('name = "x"\nseeds = [1, -2]\n[[matrix]]\nscenario = "highway"\n', 2, "seeds[1]"),
    # SUMO's --seed is a C int: such a run would fail once its network is built
    (
        'name = "x"\nseeds = {start = 2147483647, count = 2}\n[[matrix]]\nscenario = "highway"\n',
        2,
        "seeds must be at most 2147483647",
    ),
    ('name = "x"\n[[matrix]]\nscenario = "highway"\n', 1, 'missing key "seeds"'),
    ('name = "x"\nseeds = [1]\n', 1, "no [[matrix]]"),
    ('name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "motorway"\n', 4, "unknown scenario family"),
    (
        'name = "x"\nseeds = [1]\n\n[[matrix]]\nscenario = "highway"\n\n'
        '[[matrix]]\nscenario = "roundabout"\nradius = 30\n',
        9,
        "matrix[1].radius: unknown key",
    ),
    (
        'name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\nparams = { lanez = 3 }\n',
        5,
        "matrix[0].params.lanez",
    ),
    (
        'name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\nparams = { lanes = [2, 9] }\n',
        5,
        "matrix[0].params.lanes[1]",
    ),
    (
        'name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\nevents = [[], ["cut_inn"]]\n',
        5,
        "unknown event kind 'cut_inn'",
    ),
    (
        'name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "roundabout"\n\nevents = [["cut_in"]]\n',
        6,
        "matrix[0].events[0][0]: event 'cut_in' does not fit the roundabout",
    ),
    (
        'name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\nevents = ["cut_in"]\n',
        5,
        "list of event lists",
    ),
    (
        'name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\n'
        'events = [["hard_brake:decel=99"]]\n',
        5,
        "decel",
    ),
    (
        'name = "x"\nseeds = [1]\nduration = 4\n[[matrix]]\nscenario = "highway"\n'
        'events = [[{ kind = "hard_brake", at = 4 }]]\n',
        6,
        "matrix[0].events[0][0]: event 'hard_brake': at=4 s is not before the end of the run",
    ),
    # an element of an array over several lines: its own line, not the array's first
    (
        'name = "x"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\nevents = [\n  [],\n'
        '  ["cut_in"],  # fine\n  [{ kind = "hard_brake", at = 8 },\n   "cut_inn"],\n]\n',
        9,
        "matrix[0].events[2][1]: unknown event kind 'cut_inn'",
    ),
    (
        'name = "x"\nseeds = [1,\n  2,\n  -3]\n[[matrix]]\nscenario = "highway"\n',
        4,
        "seeds[2]",
    ),
    (
        'name = "x"\nseeds = [1]\nrun_timeout = 0\n[[matrix]]\nscenario = "highway"\n',
        3,
        "run_timeout: expected wall seconds > 0, got 0",
    ),
    (
        'name = "x"\nseeds = [1]\nrun_timeout = "1h"\n[[matrix]]\nscenario = "highway"\n',
        3,
        "run_timeout: expected wall seconds > 0, got '1h'",
    ),
    (
        'name = "x"\nseeds = [1]\nforecast = "cv"\n[engine.forecast]\nsteps = 40\n'
        '[[matrix]]\nscenario = "highway"\n',
        4,
        "engine: forecast.steps = 40: a run's forecasts reach 25 steps",
    ),
    (
        'name = "x"\ndescription = 3\nseeds = [1]\n[[matrix]]\nscenario = "highway"\n',
        2,
        "description: expected a string, got an integer",
    ),
]


@pytest.mark.parametrize(("text", "line", "expected"), BAD)
def test_malformed_campaign_files_exit_2_before_anything_runs(
    tmp_path, capsys, text, line, expected
):
    path = _write(tmp_path, text)
    out = tmp_path / "data"
    assert main(["campaign", str(path), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"risknet: error: {path}:{line}: "), err
    assert expected in err, err
    assert not out.exists()
    with pytest.raises(CampaignError):
        load_campaign(path)


def test_missing_file_and_bad_options_exit_2(tmp_path, capsys):
    assert main(["campaign", str(tmp_path / "nope.toml")]) == 2
    assert "no such campaign file" in capsys.readouterr().err
    assert main(["campaign", str(EXAMPLE), "--workers", "0"]) == 2
    assert main(["campaign", str(EXAMPLE), "--address", "auto"]) == 2
    assert "--engine ray" in capsys.readouterr().err
    # a Ray address where nothing listens: refused at once (ray.init retries for minutes)
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    out = tmp_path / "ray-out"
    args = ["campaign", str(EXAMPLE), "--engine", "ray", "--address", f"127.0.0.1:{port}"]
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no Ray cluster reachable there" in err[0], err
    assert not out.exists()


# -- real runs ----------------------------------------------------------------------------
@pytest.mark.sumo
def test_two_workers_complete_four_runs_and_a_rerun_does_nothing(tmp_path, capsys):
    path = _write(tmp_path, FOUR_RUNS)
    root = tmp_path / "data"
    planned = load_campaign(path).runs
    proc = risknet("campaign", path, "--workers", "2", "--out", root, "--no-progress")
    assert "4 to run on 2 workers" in proc.stdout
    rows = _rows(root)
    assert set(rows) == {r.run_id for r in planned}
    for run in planned:
        row = rows[run.run_id]
        assert row["status"] == "completed", row
        assert row["campaign"] == "t4"
        assert row["seed"] == run.seed and row["duration_s"] == 10.0
        assert row["steps"] == 100 and row["sim_time_s"] == pytest.approx(10.0)
        assert row["agent_steps"] > 0 and row["pairs_scored"] > 0
        assert json.loads(row["params"])["demand"] == 1500.0
        assert [e["kind"] for e in json.loads(row["events"])] == [e.kind for e in run.events]
        assert row["error"] is None and row["finished_at"]
    # two worker processes shared the four runs
    assert len({r["worker"] for r in rows.values()}) == 2
    agents = read_table(root, "agents")
    assert set(agents.column("run").to_pylist()) == set(rows)
    events = read_table(root, "events")
    assert len(events) == 2 and set(events.column("kind").to_pylist()) == {"hard_brake"}
    assert "campaign t4: 4 runs, 4 completed, 0 failed" in proc.stdout
    assert "hard_brake" in proc.stdout and str(root) in proc.stdout

    # nothing to run: in this process (no worker is started)
    assert main(["campaign", str(path), "--workers", "2", "--out", str(root)]) == 0
    assert "4 already completed, nothing to run" in capsys.readouterr().out
    assert _rows(root) == rows  # not one row touched
    assert main(["campaign", str(path), "--out", str(root), "--dry-run", "--force"]) == 0
    assert "4 to run, 0 already completed" in capsys.readouterr().out


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start_campaign(path, root, workers: int, background: bool = False) -> subprocess.Popen:
    """``background``: as a shell script's ``risknet campaign ... &`` starts it, with
    SIGINT ignored (and so inherited by what it spawns)."""
    return subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "campaign", path, "--workers", str(workers)]
        + ["--out", root, "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_ignore_sigint if background else None,
    )


def _worker_pid(row) -> int:
    return int(row["worker"].rsplit(":", 1)[1])  # "host:pid"


def _poll(probe, timeout: float, failure: str):
    """``probe()``'s first truthy value, asked every 20 ms (another process's state: its
    files, whether it lives); AssertionError(``failure``) once ``timeout`` s have passed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = probe()
        if found:
            return found
        time.sleep(0.02)
    raise AssertionError(failure)


def _wait_for_running_row(root, proc, timeout=120):
    def running():
        assert proc.poll() is None, "the campaign ended before any run was seen running"
        try:
            rows = pq.read_table(root / "runs.parquet").to_pylist()
        except (FileNotFoundError, OSError):
            rows = []
        return next((row for row in rows if row["status"] == "running"), None)

    return _poll(running, timeout, "no run reached status running")


@pytest.mark.sumo
def test_sigkill_of_a_worker_fails_that_run_only_and_resume_completes_it(tmp_path):
    path = _write(tmp_path, FOUR_RUNS.replace("duration = 10", "duration = 20"))
    root = tmp_path / "data"
    proc = _start_campaign(path, root, workers=2)
    try:
        victim = _wait_for_running_row(root, proc)
        pid = _worker_pid(victim)
        assert pid != proc.pid
        os.kill(pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    rows = _rows(root)
    assert len(rows) == 4
    # the run the worker was on when the kill came: the one seen running, or, on a slow
    # host where that run ended first, the worker's next one
    (killed_id, killed), *more = [(k, r) for k, r in rows.items() if r["status"] != "completed"]
    assert not more, more
    assert killed["status"] == "failed"
    assert "SIGKILL" in killed["error"] and str(pid) in killed["error"]
    assert killed["finished_at"]
    others = {k: r for k, r in rows.items() if k != killed_id}
    assert "1 failed" in out and killed_id in out
    read_table(root, "agents")  # what the killed run left still reads

    resumed = risknet("campaign", path, "--workers", "2", "--out", root, "--no-progress")
    assert "3 already completed, 1 to run" in resumed.stdout
    after = _rows(root)
    assert after[killed_id]["status"] == "completed"
    assert after[killed_id]["error"] is None
    assert {k: after[k] for k in others} == others  # the completed ones were skipped
    agents = read_table(root, "agents").select(["run", "step", "agent_id"]).to_pylist()
    mine = [(a["step"], a["agent_id"]) for a in agents if a["run"] == killed_id]
    assert len({step for step, _ in mine}) == 200
    assert len(mine) == len(set(mine))  # redone from scratch: no step written twice


ONE_LONG_RUN = 'name = "long"\nduration = 600\nseeds = [1]\n[[matrix]]\nscenario = "highway"\n'


@pytest.mark.sumo
def test_a_sigterm_to_a_worker_stops_its_run_as_an_interrupt(tmp_path):
    """A scheduler or systemd signals the whole process group: the worker's run records
    itself interrupted with every step written, not killed with its last steps lost."""
    root = tmp_path / "data"
    proc = _start_campaign(_write(tmp_path, ONE_LONG_RUN), root, workers=1)
    try:
        row = _wait_for_running_row(root, proc)
        agents = root / "agents"
        _poll(lambda: any(agents.rglob("part-*.parquet")), 120, "no part file written")
        os.kill(_worker_pid(row), signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    (after,) = _rows(root).values()
    assert after["status"] == "interrupted", after
    assert read_table(root, "agents").num_rows == after["agent_steps"] > 0


def test_a_worker_takes_a_burst_of_signals_as_one_interrupt():
    """An orphaned worker gets the parent-death SIGINT once per thread of its dead
    campaign: a second one, landing after the first's KeyboardInterrupt and before the
    run's wrap-up held signals, ended the process with the run's row 'running' and its
    last steps lost (1 killed campaign in 10 under load; the killed-campaign test above
    met it). The repeats, SIGINT or SIGTERM, are dropped."""
    code = """
import os, signal
from bridge.campaign.workers import _take_interrupts
_take_interrupts()
try:
    os.kill(os.getpid(), signal.SIGINT)
    raise SystemExit("the first SIGINT did not interrupt")
except KeyboardInterrupt:
    pass
os.kill(os.getpid(), signal.SIGINT)
os.kill(os.getpid(), signal.SIGTERM)
print("the repeats dropped")
"""
    assert "the repeats dropped" in run_python(code, timeout=60).stdout


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has ended (it is not our child: no wait() for it)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.mark.sumo
@pytest.mark.parametrize("background", [False, True], ids=["", "background"])
@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_a_killed_campaign_takes_its_workers_with_it(tmp_path, how, background):
    """Its worker used to go on as an orphan, its run 'running', and a second campaign
    took the lock and redid that run beside it: two processes writing one run. Started
    in a script's background (SIGINT ignored), its workers ignored the interrupt that
    tells them, and ran on to the end of their runs."""
    path = _write(tmp_path, ONE_LONG_RUN)
    root = tmp_path / "data"
    proc = _start_campaign(path, root, workers=1, background=background)
    try:
        row = _wait_for_running_row(root, proc)
        worker = _worker_pid(row)
        os.kill(proc.pid, how)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    if how == signal.SIGTERM:  # as Ctrl-C: the run stopped and recorded by the campaign
        assert proc.returncode == 130 and "interrupted" in err, err
    else:
        assert proc.returncode == -signal.SIGKILL
    _poll(lambda: _gone(worker), 60, "the worker went on without its campaign")
    # the worker was the row's last writer: what it left is final
    done = _rows(root)[row["run_id"]]
    assert done["status"] == "interrupted", (done, err)
    assert done["finished_at"] and done["steps"] < 6000
    # the lock is free again: the campaign resumes the run (dry run: nothing started)
    again = risknet("campaign", path, "--out", root, "--dry-run")
    assert "1 to run, 0 already completed" in again.stdout


def test_a_second_campaign_is_refused_while_a_worker_of_the_first_lives(tmp_path, capsys):
    from bridge.campaign.lock import campaign_lock, hold_shared, lock_path

    path = _write(tmp_path, FOUR_RUNS)
    root = tmp_path / "data"
    with campaign_lock(root, "t4") as held:
        assert held == lock_path(root, "t4")
        worker = hold_shared(held)  # as a worker process does, beside its campaign
        assert worker is not None
    # the campaign's process is gone; its worker still holds the lock
    assert main(["campaign", str(path), "--out", str(root), "--no-progress"]) == 2
    captured = capsys.readouterr()
    assert "already running" in captured.err and "still stopping" in captured.err
    assert captured.out == ""  # no plan printed for a campaign that does not run
    assert not (root / "runs.parquet").exists()
    worker.close()  # the worker exits
    with campaign_lock(root, "t4"):
        assert hold_shared(lock_path(root, "t4")) is not None  # shared with the campaign
    with campaign_lock(root, "t4"), pytest.raises(CampaignError, match="already running"):
        with campaign_lock(root, "t4"):
            pass
    # a worker started after another campaign took the lock runs nothing
    import fcntl

    with open(lock_path(root, "t4"), "a+") as other:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert hold_shared(lock_path(root, "t4")) is None


@pytest.mark.sumo
def test_a_run_that_raises_is_recorded_failed_and_the_exit_code_says_so(tmp_path):
    text = FOUR_RUNS.replace("seeds = [1, 2]", "seeds = [1]").replace(
        'events = [[], ["hard_brake"]]', ""
    )
    # SUMO refuses the option: the run raises before its first step
    path = _write(tmp_path, 'sumo_args = "--no-such-option"\n' + text)
    root = tmp_path / "data"
    proc = risknet("campaign", path, "--out", root, "--no-progress", check=False)
    assert proc.returncode == 1, proc.stderr
    (row,) = _rows(root).values()
    assert row["status"] == "failed"
    assert "no-such-option" in row["error"]
    assert "0 completed, 1 failed" in proc.stdout


@pytest.mark.sumo
def test_a_sumo_error_inside_a_step_keeps_its_message_when_the_worker_exits(tmp_path):
    text = FOUR_RUNS.replace("seeds = [1, 2]", "seeds = [1]").replace(
        'events = [[], ["hard_brake"]]', ""
    )
    # SUMO fails inside its (GIL-free) step at t = 3 s; the worker process exits 2
    path = _write(tmp_path, f'sumo_args = "{SUMO_FAILS_AT_3S}"\n' + text)
    root = tmp_path / "data"
    proc = risknet("campaign", path, "--out", root, "--no-progress", check=False)
    assert proc.returncode == 1, proc.stderr
    (row,) = _rows(root).values()
    assert row["status"] == "failed" and row["steps"] == 30
    assert row["error"].startswith(
        "SumoError: SUMO step failed: Could not build output file '/nonexistent-dir/state.xml'"
    ), row["error"]
    assert "exited with code 2" in row["error"]
    assert "0 completed, 1 failed" in proc.stdout
    assert read_table(root, "agents").num_rows == row["agent_steps"]


@pytest.mark.sumo
def test_a_run_past_its_time_is_stopped_recorded_failed_and_the_campaign_goes_on(tmp_path):
    """One worker: an hour-long highway run is stopped at --run-timeout (the file's
    run_timeout loses), recorded failed with the reason, and the next run completes on a
    fresh worker."""
    text = (
        'name = "slow"\nseeds = [1]\nrun_timeout = 600\n\n'
        '[[matrix]]\nscenario = "highway"\nduration = 3600\n\n'
        '[[matrix]]\nscenario = "intersection"\nduration = 2\n'
    )
    path = _write(tmp_path, text)
    root = tmp_path / "data"
    args = ("campaign", path, "--workers", "1", "--run-timeout", "12", "--out", root)
    proc = risknet(*args, "--no-progress", check=False, timeout=240)
    assert proc.returncode == 1, proc.stderr
    rows = _rows(root)
    slow = next(r for r in rows.values() if r["scenario"] == "highway")
    short = next(r for r in rows.values() if r["scenario"] == "intersection")
    assert slow["status"] == "failed"
    assert slow["error"] == (
        "timed out: still running after 12 s of wall time (run_timeout); interrupted"
    )
    assert 0 < slow["sim_time_s"] < 3600  # it ran, and what it wrote stays readable
    agents = read_table(root, "agents").column("run").to_pylist()
    assert agents.count(slow["run_id"]) == slow["agent_steps"]
    assert short["status"] == "completed"
    assert _worker_pid(short) != _worker_pid(slow)
    assert "1 completed, 1 failed" in proc.stdout
    assert "timed out" in proc.stdout


def test_a_run_that_ignores_the_interrupt_is_killed_after_the_grace(tmp_path):
    """A worker that cannot heed SIGINT (stopped here with SIGSTOP, as a SUMO step hung
    in C++ would be deaf to it) is killed once the grace is over, and its run is
    recorded as timed out, not as a crash."""
    from bridge.campaign.workers import EngineCallbacks, RunTask, run_local
    from bridge.sim.spec import RunSpec

    spec = RunSpec(scenario="highway", seed=1, duration=3600, out=tmp_path / "data")
    finished: list[dict] = []

    def started(task, pid):
        os.kill(pid, signal.SIGSTOP)

    callbacks = EngineCallbacks(started, lambda *a: None, lambda t, r: finished.append(r))
    began = time.monotonic()
    run_local([RunTask(spec)], 1, callbacks, run_timeout=1.0, grace=1.0)
    assert time.monotonic() - began >= 2.0  # the limit, then the grace
    (result,) = finished
    assert result["status"] == "failed"
    assert result["error"] == (
        "timed out: still running after 1 s of wall time (run_timeout); "
        "killed, as it did not stop within 1 s of being interrupted"
    )
    assert _gone(result["worker_pid"])


@pytest.mark.sumo
@pytest.mark.ray
def test_ray_engine_on_a_local_instance(tmp_path, capsys):
    pytest.importorskip("ray")
    path = _write(tmp_path, FOUR_RUNS.replace('events = [[], ["hard_brake"]]', ""))
    root = tmp_path / "data"
    proc = risknet(
        "campaign",
        path,
        "--engine",
        "ray",
        "--workers",
        "2",
        "--out",
        root,
        "--no-progress",
        env={"RAY_AUTH_MODE": "disabled"},
        timeout=300,
    )
    rows = _rows(root)
    assert len(rows) == 2 and all(r["status"] == "completed" for r in rows.values())
    assert all(r["campaign"] == "t4" for r in rows.values())
    assert "ray, 2 workers" in proc.stdout
    # max_calls=1: every run in a fresh worker process, none in the driver
    workers = {r["worker"] for r in rows.values()}
    assert len(workers) == 2
    # resume needs no Ray instance when nothing is left to run
    assert main(["campaign", str(path), "--engine", "ray", "--out", str(root)]) == 0
    assert "nothing to run" in capsys.readouterr().out


@pytest.mark.sumo
@pytest.mark.ray
def test_ray_cancels_a_run_past_its_time_and_records_it_failed(tmp_path):
    pytest.importorskip("ray")
    text = 'name = "slow"\nseeds = [1]\n[[matrix]]\nscenario = "highway"\nduration = 3600\n'
    root = tmp_path / "data"
    args = ("campaign", _write(tmp_path, text), "--engine", "ray", "--workers", "1")
    proc = risknet(
        *args,
        "--run-timeout",
        "6",
        "--out",
        root,
        "--no-progress",
        env={"RAY_AUTH_MODE": "disabled"},
        check=False,
        timeout=300,
    )
    assert proc.returncode == 1, proc.stderr
    (row,) = _rows(root).values()
    assert row["status"] == "failed"
    assert row["error"].startswith("timed out: still running after 6 s of wall time"), row
    assert row["finished_at"]


def test_a_forced_redo_that_fails_before_its_first_row_leaves_no_completed_row(tmp_path):
    """--force clears a completed run and redoes it; a redo that fails before writing its
    own row (here a checkpoint that does not load) must not leave the old 'completed'
    row over the cleared data, or every later resume would skip the run."""
    root = tmp_path / "data"
    code = f"""
from pathlib import Path
from bridge.campaign.runner import _settle
from bridge.campaign.workers import RunTask, run_task
from bridge.sim.run import first_record
from bridge.sim.spec import RunSpec
from bridge.store.layout import partition_dir
from bridge.store.runs import read_runs, upsert_run

root = Path({str(root)!r})
spec = RunSpec("highway", duration=5.0, out=root, run_id="redo", forecast="learned",
               forecast_checkpoint=str(root / "missing.pt"))
upsert_run(root, first_record(spec, "redo", spec.params, spec.events, status="completed"))
partition_dir(root, "agents", "highway", "redo").mkdir(parents=True)  # its earlier data
(root / "_inputs" / "redo").mkdir(parents=True)
task = RunTask(spec)
result = run_task(task)
_settle(root, task, result)
(row,) = read_runs(root).to_pylist()
left = (root / "agents").exists() and any((root / "agents").rglob("run=redo"))
print(result["status"], row["status"], left)
print(row["error"])
"""
    done = run_python(code)
    status, error = done.stdout.strip().splitlines()[-2:]
    assert status == "failed failed False"
    assert "missing.pt" in error


def test_an_unreadable_runs_file_is_one_line_and_nothing_runs(tmp_path, capsys):
    path = _write(tmp_path, FOUR_RUNS)
    root = tmp_path / "data"
    root.mkdir()
    (root / "runs.parquet").write_bytes(b"not parquet")
    for extra in ([], ["--dry-run"]):
        assert main(["campaign", str(path), "--out", str(root), "--no-progress", *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "runs.parquet: cannot read it" in err[0], err
    assert sorted(p.name for p in root.iterdir()) == ["runs.parquet"]
    assert (root / "runs.parquet").read_bytes() == b"not parquet"


@pytest.mark.parametrize("bang", ["", "!"], ids=["plain", "with-!"])
def test_the_printed_query_runs_in_a_shell_whatever_the_name_and_root_hold(tmp_path, bang):
    """The summary's duckdb line is copied into a shell: a name or a root with quotes,
    $, backquotes, backslashes or rich's [markup] must come out as written."""
    import io

    import duckdb  # noqa: F401  (the fake duckdb below runs the SQL with it)
    import pyarrow as pa
    from rich.console import Console

    from bridge.campaign.runner import CampaignResult
    from bridge.cli.campaign import print_summary, runs_query_command

    name = 'it\'s $HOME "x" `y` \\z [bold]b[/bold]' + bang
    root = tmp_path / "d'$a\"`b"
    root.mkdir()
    runs = {
        "run_id": ["r1", "r2"],
        "scenario": ["highway"] * 2,
        "events": ["(none)"] * 2,
        "status": ["completed", "failed"],
        "collisions": [0, 3],
        "campaign": [name, "other"],
    }
    pq.write_table(pa.table(runs), root / "runs.parquet")
    fake = tmp_path / "bin" / "duckdb"
    fake.parent.mkdir()
    fake.write_text(
        f"#!/bin/sh\nexec {sys.executable} -c "
        "'import sys, duckdb; print(duckdb.sql(sys.argv[2]).fetchall())' \"$@\"\n"
    )
    fake.chmod(0o755)
    path = _write(tmp_path, f"name = {json.dumps(name)}\n" + FOUR_RUNS.split("\n", 1)[1])
    campaign = load_campaign(path)
    result = CampaignResult(campaign, root, "local", 1, [], [], {}, 1.0)
    out = io.StringIO()
    print_summary(Console(file=out, width=80), result)
    printed = out.getvalue()
    assert f"campaign {name}: 4 runs" in printed
    (line,) = [ln for ln in printed.splitlines() if ln.startswith("Query it: ")]
    command = line.removeprefix("Query it: ")
    assert command == runs_query_command(root, name)
    env = {**os.environ, "PATH": f"{fake.parent}{os.pathsep}{os.environ['PATH']}"}
    expected = "[('r1', 'highway', '(none)', 'completed', 0)]"
    if bang:  # typed into an interactive bash, which expands ! even in double quotes
        got = subprocess.run(["bash", "--norc", "-i"], input=command + "\n", env=env,
                             capture_output=True, text=True)  # fmt: skip
        assert expected in got.stdout.splitlines(), (got.stdout, got.stderr)
        return
    got = subprocess.run(["sh", "-c", command], capture_output=True, text=True, env=env)
    assert got.returncode == 0, got.stderr
    assert got.stdout.strip() == expected
