"""A run whose wrap-up fails (a full disk when a hook or sink closes) still closes
everything else and writes its row as failed; a failed table write still lets the
other tables finish; a second interrupt waits for the wrap-up's end."""

import signal
import threading

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from helpers import read_table, run_python

from bridge.sim.interrupts import DebouncedInterrupt, interrupts_held
from bridge.store.sinks import BackgroundWriter, PartWriter


@pytest.mark.sumo
def test_a_hook_that_fails_to_close_leaves_the_data_and_a_failed_row(tmp_path):
    out = tmp_path / "d"
    code = f"""
from bridge.sim.run import execute_run
from bridge.sim.spec import RunSpec

class FullDisk:  # closes first: hooks close before the sinks
    lockstep = needs_scores = False
    def before_step(self, session, step): pass
    def after_step(self, state, scores): pass
    def close(self, status): raise OSError(28, "No space left on device")

class Told:  # closes after it: hears that the run failed
    lockstep = needs_scores = False
    def before_step(self, session, step): pass
    def after_step(self, state, scores): pass
    def close(self, status): print("told", status)

spec = RunSpec("intersection", duration=3.0, out={str(out)!r}, run_id="full")
try:
    execute_run(spec, hooks=[lambda context: FullDisk(), lambda context: Told()])
except OSError as exc:
    print("raised", exc.strerror)
"""
    done = run_python(code)
    assert done.stdout.strip().splitlines()[-2:] == [
        "told failed",
        "raised No space left on device",
    ]
    (row,) = pq.read_table(out / "runs.parquet").to_pylist()
    assert row["status"] == "failed" and "No space left on device" in row["error"]
    assert row["steps"] == 30
    # the sinks closed after the hook's failure: every part renamed, every step there
    assert not [p for p in out.rglob("*.tmp")]
    agents = read_table(out, "agents")
    assert agents.num_rows == row["agent_steps"] > 0
    assert max(agents.column("step").to_pylist()) == 30
    assert read_table(out, "pairs").num_rows == row["pairs_scored"] > 0


@pytest.mark.parametrize("bad_first", [True, False])
def test_a_failed_write_of_one_table_still_closes_the_others(tmp_path, bad_first):
    """Whichever table's close meets the failure (the writer raises it at the next
    submit or drain of any table), every other table writes its last rows."""
    import threading

    from bridge.store.sinks import ParquetSink

    schema = pa.schema([("step", pa.int32()), ("value", pa.float32())])
    executor = BackgroundWriter()
    good = PartWriter(tmp_path / "good", schema, flush_steps=100, executor=executor)
    bad = PartWriter(tmp_path / "bad", schema, flush_steps=2, executor=executor)
    failing = threading.Event()

    def full_disk(*args):
        assert failing.wait(30)
        raise OSError(28, "No space left on device")

    bad._write_group = full_disk
    sink = ParquetSink.__new__(ParquetSink)  # its close alone, over these two writers
    order = {"bad": bad, "good": good} if bad_first else {"good": good, "bad": bad}
    sink._closed, sink.writers, sink._executor = False, order, executor
    for writer, steps in ((bad, 2), (good, 5)):  # bad's group goes to the writer; good's waits
        for step in range(steps):
            writer.append({"step": np.full(3, step, np.int32), "value": np.ones(3, np.float32)})
    failing.set()
    executor._pool.submit(lambda: None).result()  # bad's write has failed by now
    with pytest.raises(OSError, match="No space left"):
        sink.close()
    (part,) = good.files
    assert pq.read_table(part).column("step").to_pylist() == [s for s in range(5) for _ in range(3)]
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.sumo
def test_a_start_that_fails_leaves_nothing_and_the_id_can_be_tried_again(tmp_path):
    """A sink that cannot be made (after SUMO and the Parquet sink started): the run's
    inputs and the sinks' empty parts go, so the same --run-id is not refused later."""
    out = tmp_path / "d"
    code = f"""
import sys
from bridge.sim.run import execute_run
from bridge.sim.spec import RunSpec

def broken(context):
    raise ConnectionError("no such endpoint (test)")

spec = RunSpec("intersection", duration=2.0, out={str(out)!r}, run_id="again")
if sys.argv[1] == "fail":
    try:
        execute_run(spec, sinks=[broken])
    except ConnectionError as exc:
        print("raised", exc)
else:
    print(execute_run(spec).status)
"""

    def python(arg):
        return run_python(code, arg).stdout.strip().splitlines()[-1]

    assert python("fail") == "raised no such endpoint (test)"
    left = [p.relative_to(out) for p in out.rglob("*") if p.is_file()] if out.exists() else []
    assert left == []
    assert python("run") == "completed"
    (row,) = pq.read_table(out / "runs.parquet").to_pylist()
    assert row["run_id"] == "again" and row["status"] == "completed"


@pytest.mark.sumo
def test_a_first_row_that_cannot_be_written_closes_sumo_and_leaves_nothing(tmp_path):
    """The run's first row is written after SUMO started (a full disk, a runs.parquet
    spoiled since the check): SUMO is closed, so the error reaches the real stderr and
    not SUMO's log, and the run's inputs and empty parts go."""
    out = tmp_path / "d"
    code = f"""
import sys
import bridge.sim.run as run
from bridge.sim.spec import RunSpec

def full(root, record):
    raise OSError("No space left on device (test)")

run.upsert_run = full
try:
    run.execute_run(RunSpec("intersection", duration=2.0, out={str(out)!r}, run_id="r"))
except OSError as exc:
    print("raised", exc, file=sys.stderr)
"""
    done = run_python(code)
    assert "raised No space left on device (test)" in done.stderr
    left = [p.relative_to(out) for p in out.rglob("*") if p.is_file()] if out.exists() else []
    assert left == []


@pytest.mark.sumo
def test_an_interrupt_just_after_the_first_row_ends_the_run_interrupted(tmp_path):
    """A campaign killed just as its worker began a run (the worker is interrupted): the
    interrupt came after the run's first row and before its loop's wrap-up was in place,
    and the row said 'running' for good (3 of 20 kills under load), its tables unclosed
    or cleared."""
    out = tmp_path / "d"
    code = f"""
import os, signal
import bridge.sim.run as run
from bridge.sim.spec import RunSpec

real = run.upsert_run
def then_interrupted(root, record):
    real(root, record)
    if record.status == "running":  # the first row: Ctrl-C at once, as the kill does
        os.kill(os.getpid(), signal.SIGINT)
run.upsert_run = then_interrupted
try:
    run.execute_run(RunSpec("intersection", duration=2.0, out={str(out)!r}, run_id="r"))
except KeyboardInterrupt:
    print("interrupted")
"""
    done = run_python(code)
    assert done.stdout.strip().splitlines()[-1] == "interrupted"
    (row,) = pq.read_table(out / "runs.parquet").to_pylist()
    assert row["status"] == "interrupted" and row["finished_at"], row
    assert row["steps"] == 0
    assert not [p for p in out.rglob("*.tmp")]  # every table closed
    assert read_table(out, "agents").num_rows == 0


@pytest.mark.sumo
def test_a_start_whose_cleanup_fails_gives_the_signal_handlers_back(tmp_path):
    """The interrupts held from the first row on are let go whatever the start's cleanup
    meets: Ctrl-C was swallowed for the rest of a campaign worker's life."""
    out = tmp_path / "d"
    code = f"""
import signal
import bridge.sim.run as run
from bridge.sim.spec import RunSpec

def full(root, record):
    raise OSError("No space left on device (test)")
def stuck(root, scenario, run_id):
    raise OSError("Device or resource busy (test)")
run.upsert_run, run.clear_run = full, stuck
try:
    run.execute_run(RunSpec("intersection", duration=2.0, out={str(out)!r}, run_id="r"))
except OSError as exc:
    print("raised", exc)
print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)
"""
    done = run_python(code)
    assert done.stdout.strip().splitlines()[-2:] == [
        "raised Device or resource busy (test)",
        "True",
    ]


def _interrupt_me() -> None:
    signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)


def test_an_interrupt_in_the_block_waits_for_its_end():
    before = signal.getsignal(signal.SIGINT)
    done = []
    with pytest.raises(KeyboardInterrupt):
        with interrupts_held():
            _interrupt_me()
            done.append("the rest of the wrap-up")
    assert done == ["the rest of the wrap-up"]
    assert signal.getsignal(signal.SIGINT) is before
    with interrupts_held():  # none: nothing raised
        done.append("again")
    assert done[-1] == "again"


def test_outside_the_main_thread_nothing_changes():
    seen = []

    def work():
        with interrupts_held():
            seen.append(signal.getsignal(signal.SIGINT))

    thread = threading.Thread(target=work)
    thread.start()
    thread.join()
    assert seen == [signal.getsignal(signal.SIGINT)]


def test_a_terminate_the_command_turned_into_an_interrupt_is_held_too():
    from bridge.sim.interrupts import terminate_as_interrupt

    done = []
    with terminate_as_interrupt():
        with pytest.raises(KeyboardInterrupt):
            with interrupts_held():
                signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)
                done.append("the rest of the wrap-up")
    assert done == ["the rest of the wrap-up"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_burst_of_signals_interrupts_once_and_a_later_signal_again():
    now = [100.0]
    handler = DebouncedInterrupt(burst_s=1.0, clock=lambda: now[0])
    with pytest.raises(KeyboardInterrupt):
        handler(signal.SIGINT, None)
    now[0] += 0.2
    handler(signal.SIGINT, None)  # a repeat within the burst: dropped
    now[0] += 0.7
    handler(signal.SIGTERM, None)  # 0.9 s after the one that interrupted: still dropped
    now[0] += 0.2
    with pytest.raises(KeyboardInterrupt):  # 1.1 s after it: the first may have been lost
        handler(signal.SIGINT, None)
