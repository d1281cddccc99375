"""One headless run: build the scenario, step SUMO, score every step, feed the sinks.

The step loop is the one place where work between steps happens: ``hooks``
run before every step (event injectors today; external commands and
forecasts later) and every sink receives every step.
"""

from __future__ import annotations

import contextlib
import json
import secrets
import time as wallclock
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Protocol

import numpy as np

import sumo_scenarios
from bridge.events import EventHookFactory, event_hook, events_json, resolve_events
from bridge.sim.allocator import GIVE_BACK_GROWTH, give_back_freed_heap
from bridge.sim.finisher import StepFinisher
from bridge.sim.interrupts import interrupts_held
from bridge.sim.session import StepState, SumoSession, build_sumo_command
from bridge.sim.spec import RunSpec
from bridge.store.layout import INPUTS_DIR, clear_run
from bridge.store.runs import RunRecord, stored_run, upsert_run
from bridge.store.sinks import ParquetSink, Sink, close_all, close_run, failure_text
from risknet.engine import score_frame, score_frames
from risknet.frame import AgentKind, PairScores, ScoredSteps


class StepHook(Protocol):
    """Work between steps (event injectors, later external commands and forecasts).

    ``before_step`` may act on SUMO through ``session.sumo`` (the libsumo module;
    removing a vehicle or person there also drops the session's subscription, which
    libsumo needs, see ``bridge.sim.session._UnsubscribeOnRemove``).

    ``lockstep`` (default True when a hook does not say): the hook needs each
    step's scores (its ``after_step``) before the next ``before_step``, so steps are
    scored on the stepping thread. A hook that does not act on SUMO sets it False
    and the run scores on its second thread while SUMO steps (see ``execute_run``).

    ``needs_scores`` (default True when a hook does not say): its ``after_step``
    reads or changes each step's scores. When no hook needs them, ``after_step`` is
    not called, and the run may score several steps in one engine call
    (``bridge.sim.finisher``).
    """

    lockstep: bool
    needs_scores: bool

    def before_step(self, session: SumoSession, step: int) -> None: ...

    def after_step(self, state: StepState, scores: PairScores) -> None: ...

    def close(self, status: str) -> None: ...


@dataclass(frozen=True)
class RunContext:
    """What a sink or hook factory gets to know about the run it serves."""

    run_id: str
    spec: RunSpec
    params: dict  # resolved scenario parameters
    built: sumo_scenarios.BuiltScenario
    root: Path


SinkFactory = Callable[[RunContext], Sink]
HookFactory = Callable[[RunContext], StepHook]


@dataclass
class TopPair:
    value: float  # of the measure ranked (field, or risk_forecast)
    time: float
    ego_id: str
    other_id: str
    ego_kind: str
    other_kind: str
    distance: float
    rel_speed: float


@dataclass
class RunSummary:
    run_id: str
    scenario: str
    status: str
    steps: int
    sim_time_s: float
    wall_time_s: float
    agents_by_kind: dict[str, int]
    agent_steps: int
    pairs_scored: int
    collisions: int
    max_agents_per_step: int
    top_pairs: list[TopPair]  # by field
    out: Path
    # [s] wall time by phase: "sumo" (SUMO's step), "state" (its results read into a
    # Frame), "engine", "hooks", one entry per sink class, "bookkeeping" (the
    # summary's running figures), "finish" (after the last step: closing, encounters),
    # "waiting for the finisher" (the stepping thread, when the second thread lagged)
    phase_time_s: dict[str, float] = field(default_factory=dict)
    # the phases that ran on the second thread, overlapping SUMO's steps (for most
    # steps: ``background_steps`` of them; see bridge.sim.finisher for when it is used)
    background_phases: tuple[str, ...] = ()
    background_steps: int = 0
    top_forecast_pairs: list[TopPair] = field(default_factory=list)  # by risk_forecast

    @property
    def agents(self) -> int:
        return sum(self.agents_by_kind.values())


def new_run_id(scenario: str, seed: int) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
    return f"{scenario}-s{seed}-{stamp}-{secrets.token_hex(3)}"


class _TopPairs:
    """The encounters of a run with the highest ``measure``, one entry per unordered pair
    (vectorised per step)."""

    def __init__(self, measure: str = "field", keep: int = 10) -> None:
        self.measure, self.keep = measure, keep
        self.best: dict[tuple[str, str], TopPair] = {}
        # the k-th best value so far, kept between steps: sorting the entries on every
        # step cost more than the rest of this method (profile in docs/performance.md)
        self.floor = -np.inf

    def update(self, scores) -> None:
        values = scores.measures.get(self.measure)
        if values is None or values.size == 0:
            return
        # Only pairs above the current k-th best can enter: usually none, so
        # the per-pair bookkeeping below runs on a handful of rows at most.
        # An undefined value (NaN) compares false: it never ranks.
        self._enter(scores, values, np.flatnonzero(values > self.floor), scores.frame.time)

    def update_steps(self, batch: ScoredSteps) -> None:
        """:meth:`update` with each step of ``batch`` in turn (the same result), after
        one look at the whole batch: usually no row can enter."""
        if len(batch) == 1:
            self.update(batch.scores)
            return
        values = batch.scores.measures.get(self.measure)
        if values is None or values.size == 0:
            return
        rows = np.flatnonzero(values > self.floor)  # the floor only rises: a superset
        if rows.size == 0:
            return
        step = np.searchsorted(batch.pair_bounds, rows, side="right") - 1
        steps, starts = np.unique(step, return_index=True)
        ends = [*starts[1:].tolist(), rows.size]
        for k, lo, hi in zip(steps.tolist(), starts.tolist(), ends, strict=True):
            candidates = rows[lo:hi]
            candidates = candidates[values[candidates] > self.floor]  # the floor now
            self._enter(batch.scores, values, candidates, batch.frames[k].time)

    def _enter(self, scores, values, candidates: np.ndarray, time: float) -> None:
        """One step's rows above the floor (indices into ``scores``) into the ranking."""
        if candidates.size == 0:
            return
        if candidates.size > 2 * self.keep:
            top = np.argpartition(-values[candidates], 2 * self.keep - 1)[: 2 * self.keep]
            candidates = np.sort(candidates[top])
        frame, pairs = scores.frame, scores.pairs
        for idx in candidates[np.argsort(-values[candidates], kind="stable")]:
            i, j = int(pairs.i[idx]), int(pairs.j[idx])
            ego, other = str(frame.agent_id[i]), str(frame.agent_id[j])
            key = (min(ego, other), max(ego, other))
            value = float(values[idx])
            if key in self.best and self.best[key].value >= value:
                continue
            self.best[key] = TopPair(
                value=value,
                time=time,
                ego_id=ego,
                other_id=other,
                ego_kind=AgentKind(int(frame.kind[i])).label,
                other_kind=AgentKind(int(frame.kind[j])).label,
                distance=float(scores.measures["distance"][idx]),
                rel_speed=float(np.hypot(frame.vx[i] - frame.vx[j], frame.vy[i] - frame.vy[j])),
            )
        if len(self.best) > 5 * self.keep:
            kept = sorted(self.best.items(), key=lambda kv: _rank(kv[1]))[: self.keep]
            self.best = dict(kept)
        if len(self.best) >= self.keep:
            self.floor = sorted(t.value for t in self.best.values())[-self.keep]

    def result(self) -> list[TopPair]:
        return sorted(self.best.values(), key=_rank)[: self.keep]


def _rank(pair: TopPair) -> tuple:
    """Highest value first; of equal values the earliest, then by ids: an order that
    does not depend on how the steps were handed over."""
    return (-pair.value, pair.time, pair.ego_id, pair.other_id)


class _Tally:
    """The summary's running figures and the wall time by phase, updated once per step."""

    def __init__(self, sinks: Sequence[Sink]) -> None:
        self.steps = self.agent_steps = self.pairs_scored = self.collisions = 0
        self.max_agents = 0
        self.max_field = 0.0
        self.top = _TopPairs("field")
        self.top_forecast = _TopPairs("risk_forecast")
        self.phase: dict[str, float] = {"engine": 0.0, "hooks": 0.0, "bookkeeping": 0.0}
        for sink in sinks:
            self.phase.setdefault(type(sink).__name__, 0.0)

    def record(self, states: Sequence[StepState], batch: ScoredSteps, sinks: Sequence[Sink]):
        """Feed the sinks with consecutive steps (one or several scored together), then
        count them."""
        t0 = wallclock.perf_counter()
        each = None  # the steps' own scores, made once for the sinks that need them
        for sink in sinks:
            write_steps = getattr(sink, "write_steps", None)
            if write_steps is not None:
                write_steps(states, batch)
            else:
                if each is None:
                    each = [batch.step_scores(k) for k in range(len(batch))]
                for state, scores in zip(states, each, strict=True):
                    sink.write(state, scores)
            t1 = wallclock.perf_counter()
            self.phase[type(sink).__name__] += t1 - t0
            t0 = t1
        scores = batch.scores
        self.top.update_steps(batch)
        self.top_forecast.update_steps(batch)
        self.steps += len(batch)
        self.agent_steps += scores.frame.n
        self.pairs_scored += scores.pairs.size
        self.collisions += sum(len(state.collisions) for state in states)
        self.max_agents = max(self.max_agents, max(state.frame.n for state in states))
        if scores.pairs.size:
            self.max_field = max(self.max_field, float(scores.measures["field"].max()))
        self.phase["bookkeeping"] += wallclock.perf_counter() - t0


def _after_row_group(steps: int) -> None:
    """Give the freed heap back after a Parquet row group of ``steps`` steps.

    A group of one step is a dense scene's (a step with more rows than a group
    holds): its transient buffers are tens of MB, and giving them back after every
    such step keeps them out of the peak (a 60 s 5,000-vehicle city: 519-524 MiB
    against 575-588 MiB given back only on growth), for a few per cent of a step
    that takes 100 ms or more. The groups of smaller scenes span many steps, whose
    pages a give-back after each group would fault in again: those give back only
    once resident memory has grown (``bridge.sim.allocator``)."""
    give_back_freed_heap(None if steps == 1 else GIVE_BACK_GROWTH)


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return ""


def first_record(spec: RunSpec, run_id: str, params: dict, events, status="running"):
    """The row a run starts with in ``runs.parquet`` (what its spec says); also the row
    a campaign writes for a run whose worker died before it could write its own."""
    return RunRecord(
        run_id=run_id,
        scenario=spec.scenario,
        params=json.dumps(params, sort_keys=True),
        seed=spec.seed,
        events=events_json(tuple(events)),
        duration_s=spec.duration,
        step_length_s=spec.step_length,
        status=status,
        started_at=datetime.now(UTC).isoformat(timespec="seconds"),
        sumo_args=" ".join(spec.sumo_args),
        campaign=spec.campaign,
        forecast=_forecast_label(spec),
    )


def _forecast_label(spec: RunSpec) -> str:
    if spec.forecast is None:
        return ""
    if spec.forecast_checkpoint is None:
        return spec.forecast
    import hashlib

    try:
        digest = hashlib.sha256(Path(spec.forecast_checkpoint).read_bytes()).hexdigest()
    except OSError:  # the forecaster refuses it with the reason
        return spec.forecast
    return f"{spec.forecast}:{digest[:12]}"


def execute_run(
    spec: RunSpec,
    *,
    hooks: Sequence[HookFactory] = (),
    sinks: Sequence[SinkFactory] = (),
    on_step: Callable[[float, int, int], None] | None = None,
) -> RunSummary:
    """Run one simulation to ``spec.duration`` and return its summary.

    ``hooks`` and ``sinks`` are factories called with the :class:`RunContext`
    once the scenario is built; the Parquet sink is always first.
    ``on_step(sim_time, agents, pairs)`` is called after each step (progress).
    The run's row in ``runs.parquet`` is kept up to date whatever happens.
    """
    run = _Run(spec, hooks, on_step)
    run.start(sinks)
    return run.loop()


class _Run:
    """One run from its prepared inputs to its final row: the state that the step
    loop, the finishing of each step and the wrap-up share."""

    def __init__(self, spec: RunSpec, hooks: Sequence[HookFactory], on_step) -> None:
        self.spec = spec
        self.on_step = on_step
        self.params = sumo_scenarios.resolve_params(spec.scenario, spec.params)
        # EventError before any write
        events = resolve_events(spec.scenario, self.params, spec.events, spec.duration)
        if not any(isinstance(h, EventHookFactory) for h in hooks):
            # writes the events table, empty without events; first, so that the hooks
            # given (external control) have the last word on the vehicles they drive
            hooks = [event_hook(events), *hooks]
        elif events:
            raise ValueError("events given twice: in RunSpec.events and as an event hook")
        from bridge.sim.forecast import Forecaster, ForecastHookFactory

        given = any(isinstance(h, ForecastHookFactory) for h in hooks)  # e.g. a shared predictor
        if spec.forecast is not None and not given:  # a checkpoint that does not load: no write
            forecaster = Forecaster(spec.forecast, spec.scenario, spec.forecast_checkpoint)
            hooks = [*hooks, ForecastHookFactory(forecaster, spec.store_forecasts)]
        self.hook_factories = hooks
        self.run_id = spec.run_id or new_run_id(spec.scenario, spec.seed)
        self.root = Path(spec.out)
        # Refused before anything is written: building the inputs would replace the
        # stored run's demand and append to its SUMO log.
        found = stored_run(self.root, self.run_id)
        if found is not None:
            raise FileExistsError(f"run {self.run_id} already has data under {found}")
        self.inputs = self.root / INPUTS_DIR / self.run_id
        self.inputs.mkdir(parents=True)
        try:
            self.built = sumo_scenarios.build(
                spec.scenario, self.params, spec.seed, spec.duration, self.inputs
            )
        except BaseException:  # (a netconvert error, Ctrl-C) the id stays free to retry
            self._leave_nothing()
            raise
        self.started = wallclock.perf_counter()
        self.record = first_record(spec, self.run_id, self.params, events)
        self.record.net_hash = self.built.net_hash
        self.record.engine_config = json.dumps(spec.engine.to_dict(), sort_keys=True)
        self.record.sumo_version = _version("eclipse-sumo")
        self.record.risknet_version = _version("risknet")
        self.status, self.error = "failed", None

    def _leave_nothing(self) -> None:
        """A start that failed before the run's row was written leaves nothing under its
        id (its inputs, the sinks' empty parts, folders it made), so the same id can be
        tried again; everything there is this attempt's, as a stored id is refused."""
        clear_run(self.root, self.spec.scenario, self.run_id)
        for folder in (self.root / INPUTS_DIR, self.root):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty

    def start(self, sink_factories: Sequence[SinkFactory]) -> None:
        """Start SUMO, then the sinks and hooks; the run's first row is written last."""
        spec, built = self.spec, self.built
        command = build_sumo_command(
            net_file=str(built.net_file),
            route_files=tuple(str(p) for p in built.route_files),
            additional_files=tuple(str(p) for p in built.additional_files),
            scenario_options=tuple(built.sumo_options),
            step_length=spec.step_length,
            seed=spec.seed,
            duration=spec.duration,
            extra_args=spec.sumo_args,
        )
        self.session = SumoSession(
            command, log_path=self.inputs / "sumo.log", release_gil=spec.release_gil
        )
        try:
            self.session.start()
        except BaseException:
            self._leave_nothing()
            raise
        context = RunContext(
            run_id=self.run_id, spec=spec, params=self.params, built=built, root=self.root
        )
        self.sinks: list[Sink] = []
        self.hooks: list[StepHook] = []
        self.finisher: StepFinisher | None = None
        # From the first row on, only loop's wrap-up may end the run, so an interrupt is
        # held from just before the row until loop's try: one that came just after the
        # row (a campaign killed as its worker began a run: the worker is interrupted)
        # left the row 'running' for good, the data cleared or the tables unclosed.
        self._until_loop = contextlib.ExitStack()
        try:
            self.parquet = ParquetSink(
                self.root,
                spec.scenario,
                self.run_id,
                spec.step_length,
                spec.flush_steps,
                after_group=_after_row_group,
            )
            self.sinks.append(self.parquet)
            self.sinks.extend(factory(context) for factory in sink_factories)
            self.hooks.extend(factory(context) for factory in self.hook_factories)
            self.tally = _Tally(self.sinks)
            # With SUMO's step off the GIL, a second thread finishes each step (scores it
            # unless a hook needs the scores before the next step, then the sinks and the
            # tally) while SUMO computes the next one. Results are the same either way.
            self.lockstep = any(getattr(hook, "lockstep", True) for hook in self.hooks)
            self.hooks_with_scores = [h for h in self.hooks if getattr(h, "needs_scores", True)]
            # Unless a hook needs each step's scores, steps waiting to be finished are
            # scored and written several at a time (bridge.sim.finisher).
            batched = not self.lockstep and not self.hooks_with_scores
            self.finisher = StepFinisher(
                self._finish_step,
                background=self.session.releases_gil,
                finish_many=self._finish_steps if batched else None,
            )
            self.session.on_fatal.append(self._on_sumo_failure)
            self._until_loop.enter_context(interrupts_held())
            upsert_run(self.root, self.record)
        except BaseException:
            # what was made before the failure (extend keeps the items made so far); the
            # start's own error is the one to see. SUMO is closed too: while it is open
            # the process's stderr goes to its log, and the error would end up there.
            try:
                if self.finisher is not None:
                    self.finisher.close(raise_error=False)
                close_all((*self.hooks, *self.sinks), "failed")
                self.session.close()
                self._leave_nothing()
            finally:
                # the handlers back whatever the cleanup met; a held interrupt is
                # raised now (it was one all along)
                self._until_loop.close()
            raise

    def _score(self, state: StepState) -> tuple[StepState, PairScores]:
        t0 = wallclock.perf_counter()
        scores = score_frame(state.frame, self.spec.engine)
        t1 = wallclock.perf_counter()
        for hook in self.hooks_with_scores:
            # a hook may hand back the state with its collisions annotated (events)
            state = hook.after_step(state, scores) or state
        self.tally.phase["engine"] += t1 - t0
        self.tally.phase["hooks"] += wallclock.perf_counter() - t1
        return state, scores

    def _finish_step(self, state: StepState, scores: PairScores | None) -> None:
        if scores is None:
            state, scores = self._score(state)
        self.tally.record((state,), ScoredSteps.of_one(scores), self.sinks)
        if self.on_step is not None:
            self.on_step(state.frame.time, state.frame.n, scores.pairs.size)

    def _finish_steps(self, states: Sequence[StepState]) -> None:
        """Several consecutive steps, none scored yet, when no hook needs the scores."""
        t0 = wallclock.perf_counter()
        batch = score_frames([state.frame for state in states], self.spec.engine)
        self.tally.phase["engine"] += wallclock.perf_counter() - t0
        self.tally.record(states, batch, self.sinks)
        if self.on_step is not None:
            for k, state in enumerate(states):
                pairs = int(batch.pair_bounds[k + 1] - batch.pair_bounds[k])
                self.on_step(state.frame.time, state.frame.n, pairs)

    def _on_sumo_failure(self, message: str) -> None:
        # SUMO failed inside a GIL-free step: the process exits after this, so the
        # run is wrapped up here, as the ``finally`` of ``loop`` would (bridge.sim.nogil_step).
        self.status, self.error = "failed", f"SumoError: {message}"
        self.finisher.close(raise_error=False)
        self._wrap_up()

    def loop(self) -> RunSummary:
        """Step to the spec's duration; wrap up whatever happens."""
        session, finisher = self.session, self.finisher
        # A lock-step run hands each scored step to the finisher only after the hooks'
        # next before_step (a controller's query, the events' actions), just before
        # SUMO's GIL-free step: the sinks then run beside SUMO's step instead of
        # holding the GIL while the stepping thread encodes and sends the query
        # (docs/performance.md, "Where a lock-step step goes"). Order and results
        # are the same.
        pending = None
        try:
            self._until_loop.close()  # an interrupt held since the first row raises here
            step = 0
            while session.time + 0.5 * session.step_length < self.spec.duration:
                for hook in self.hooks:
                    hook.before_step(session, step)
                if pending is not None:
                    finisher.submit(*pending)
                    pending = None
                state = session.step()
                step += 1
                if self.lockstep:
                    pending = (*self._score(state), session.last_sumo_cpu_s)
                else:
                    finisher.submit(state, None, session.last_sumo_cpu_s)
            if pending is not None:
                finisher.submit(*pending)
                pending = None
            finisher.close()
            self.status = "completed"
        except KeyboardInterrupt:
            self.status, self.error = "interrupted", "interrupted by the user"
            raise
        except BaseException as exc:
            self.error = failure_text(exc)
            raise
        finally:
            with interrupts_held():
                # a step scored but not handed on (a failed query, an interruption) is
                # still written: what the run had is on disk
                if pending is not None:
                    with contextlib.suppress(Exception):
                        finisher.submit(*pending)
                finisher.close(raise_error=False)
                session.close()
                by_kind = self._wrap_up()
        return self._summary(by_kind)

    def _wrap_up(self) -> dict[str, int]:
        """Close everything, write the run's final row (from either exit path); the
        agents that departed, by kind."""
        session, tally, record = self.session, self.tally, self.record
        sim_time = session.last_time
        t1 = wallclock.perf_counter()
        # Every hook and sink is closed and the run's row written even if one of them
        # fails: the others' last rows are kept and the row does not stay "running".
        self.status, self.error, encounters, failure = close_run(
            (*self.hooks, *self.sinks), self.parquet, self.status, self.error
        )
        if encounters is not None:
            record.encounters = encounters
        tally.phase["finish"] = wallclock.perf_counter() - t1
        tally.phase.update(sumo=session.sumo_time_s, state=session.state_time_s)
        if session.releases_gil:
            tally.phase["waiting for the finisher"] = self.finisher.wait_s
        by_kind = {
            k.label: session.departed_by_kind[int(k)]
            for k in AgentKind
            if session.departed_by_kind[int(k)]
        }
        record.status = self.status
        record.error = self.error
        record.finished_at = datetime.now(UTC).isoformat(timespec="seconds")
        record.wall_time_s = wallclock.perf_counter() - self.started
        record.sim_time_s = sim_time
        record.steps = tally.steps
        record.agents = sum(by_kind.values())
        record.agents_by_kind = json.dumps(by_kind, sort_keys=True)
        record.agent_steps = tally.agent_steps
        record.pairs_scored = tally.pairs_scored
        record.collisions = tally.collisions
        record.teleports = session.teleports
        record.max_field = tally.max_field
        upsert_run(self.root, record)
        if failure is not None:
            raise failure
        return by_kind

    def _summary(self, by_kind: dict[str, int]) -> RunSummary:
        tally, finisher = self.tally, self.finisher
        background = (
            *(() if self.lockstep else ("engine", "hooks")),
            *(type(sink).__name__ for sink in self.sinks),
            "bookkeeping",
        )
        return RunSummary(
            run_id=self.run_id,
            scenario=self.spec.scenario,
            status=self.status,
            steps=tally.steps,
            sim_time_s=self.record.sim_time_s,
            wall_time_s=self.record.wall_time_s,
            agents_by_kind=by_kind,
            agent_steps=tally.agent_steps,
            pairs_scored=tally.pairs_scored,
            collisions=tally.collisions,
            max_agents_per_step=tally.max_agents,
            top_pairs=tally.top.result(),
            top_forecast_pairs=tally.top_forecast.result(),
            out=self.root,
            phase_time_s=tally.phase,
            background_phases=background if 2 * finisher.background_steps > tally.steps else (),
            background_steps=finisher.background_steps,
        )


__all__ = [
    "HookFactory",
    "RunContext",
    "RunSpec",
    "RunSummary",
    "SinkFactory",
    "StepHook",
    "TopPair",
    "execute_run",
    "new_run_id",
]
