"""The Parquet sink's writer thread: tasks in order, one waiting per lane (table)."""

import threading

import pytest

from bridge.store.sinks import BackgroundWriter


def _blocked(release: threading.Event, ran: list, name: str):
    def task():
        assert release.wait(30), "the test never released the task"
        ran.append(name)

    return task


def test_a_lane_waits_only_for_its_own_previous_task():
    writer = BackgroundWriter()
    ran: list[str] = []
    release_a = threading.Event()
    try:
        writer.submit(_blocked(release_a, ran, "a1"), lane="agents")
        # another lane's task queues behind it without blocking the submitter
        writer.submit(ran.append, "b1", lane="pairs")
        # the first lane's next task waits until its previous one has run
        # (what had run when its submit returned: a1 at least, whenever the thread got there)
        submitting, returned = threading.Event(), threading.Event()
        seen_on_return: list[str] = []

        def second_of_a():
            submitting.set()
            writer.submit(ran.append, "a2", lane="agents")
            seen_on_return.extend(ran)
            returned.set()

        assert ran == []  # b1's submit returned while a1 was still held
        submitter = threading.Thread(target=second_of_a)
        submitter.start()
        assert submitting.wait(30)
        # a1 is still held: a submit that did not wait would return now, with a1 not run
        # (a slow machine can only make this pass late, never fail wrongly)
        assert not returned.wait(0.2)
        release_a.set()
        assert returned.wait(30)
        submitter.join(30)
        assert seen_on_return[:1] == ["a1"]
        writer.drain()
        assert ran == ["a1", "b1", "a2"]  # submission order, one thread
    finally:
        release_a.set()
        writer.shutdown()


def test_a_failed_task_is_raised_at_the_next_submit_of_its_lane_and_at_drain():
    writer = BackgroundWriter()
    release = threading.Event()

    def fails():
        raise OSError("disk full")

    def fails_when_released():
        assert release.wait(30), "the test never released the task"
        fails()

    try:
        writer.submit(fails, lane="pairs")
        with pytest.raises(OSError, match="disk full"):
            writer.submit(lambda: None, lane="pairs")
        writer.submit(fails_when_released, lane="agents")
        writer.submit(lambda: None, lane="pairs")  # another lane's task: not waited for
        release.set()
        with pytest.raises(OSError, match="disk full"):
            writer.drain()
        writer.drain()  # everything collected: nothing left to raise
    finally:
        release.set()
        writer.shutdown()
