"""The run side of what a viewer needs: the ``network`` queryable, and a budget that
publishes a step's tables together or not at all."""

from __future__ import annotations

import dataclasses
import itertools
import socket
import time

from bridge.benchmarks.zenoh import synthetic_step
from bridge.live.bus import LiveBus
from bridge.live.network import NetworkQueryable, query_network
from bridge.live.sink import ZenohSink
from bridge.live.subscriber import RiskSubscriber
from risknet.frame import PairScores

SHAPES = {"schema": 1, "bounds": [0, -1, 10, 1], "junctions": [],
          "lanes": [{"id": "e_0", "width": 3.5, "shape": [0.0, 0.0, 10.0, 0.0]}]}  # fmt: skip


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_network_queryable_answers_with_the_shapes_until_closed():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with LiveBus.open(listen=[endpoint]) as bus:
        with RiskSubscriber("risknet/net/**", connect=[endpoint]) as viewer:
            queryable = NetworkQueryable(bus.session, "net", SHAPES)
            answers: list[dict] = []

            def answered() -> bool:  # the declaration reaches the other session first
                try:
                    answers.append(query_network(viewer.session, "net", timeout=1.0))
                except LookupError:
                    return False
                return True

            wait_for(answered, 10, "the queryable to answer")
            assert answers == [{"run_id": "net", **SHAPES}]
            assert queryable.queries >= 1
            queryable.close()
            try:
                query_network(viewer.session, "net", timeout=0.5)
            except LookupError as exc:
                assert "did not answer risknet/net/network" in str(exc)
            else:
                raise AssertionError("a closed queryable answered")


def test_a_budget_skips_whole_steps_never_one_table_of_a_step():
    from bridge.sim.session import StepState

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with LiveBus.open(listen=[endpoint]) as bus:
        with RiskSubscriber("risknet/budget/**", connect=[endpoint], liveliness=False):
            sink = ZenohSink(bus.session, "budget", alerts=[], budget=0.5)
            # The bucket answers yes, no, yes, no...: asked once per table, it would
            # publish every step's pairs and none of its agents.
            answers = itertools.cycle([True, False])
            sink._within_budget = lambda: next(answers)
            wait_for(lambda: sink.subscribed("pairs") and sink.subscribed("agents"), 10, "matching")
            base = synthetic_step(500)
            for k in range(1, 21):
                frame = dataclasses.replace(base.frame, step=k, time=k * 0.1)
                scores = PairScores(frame=frame, pairs=base.pairs, measures=base.measures)
                sink.write(StepState(frame, ()), scores)
                wait_for(lambda: not sink.queued_steps, 10, "the hand-off queue")
            wait_for(lambda: sum(sink.published.values()) >= 20, 10, "the publisher thread")
            sink.close("completed")
    # what the publisher decided (what arrives may still lose messages to DROP)
    assert sink.dropped_steps == 0
    assert sink.published["pairs"] == sink.published["agents"] == 10
    assert sink.over_budget["pairs"] == sink.over_budget["agents"] == 10


def test_a_run_hands_the_queryable_its_batches_whole(tmp_path, monkeypatch):
    # The queryable writes nothing per step: the run must not cut each step's own
    # scores out of a batch for it (the Parquet sink takes batches whole too).
    from bridge.sim.network import network_sink_factory
    from bridge.sim.run import execute_run
    from bridge.sim.spec import RunSpec
    from risknet.frame import ScoredSteps

    cut = []
    step_scores = ScoredSteps.step_scores
    monkeypatch.setattr(
        ScoredSteps, "step_scores", lambda self, k: cut.append(k) or step_scores(self, k)
    )
    with LiveBus.open(listen=[f"tcp/127.0.0.1:{free_port()}"]) as bus:
        summary = execute_run(
            RunSpec("roundabout", duration=5.0, out=tmp_path / "data"),
            sinks=[network_sink_factory(bus)],
        )
    assert summary.status == "completed" and summary.steps == 50
    assert cut == []
