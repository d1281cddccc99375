"""Encounters and post-encroachment time on hand-made trajectories."""

import contextlib

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

import bridge.store.encounters as encounters_module
from bridge.store.encounters import (
    EncounterParams,
    EncounterTracker,
    classify_conflict_angles,
    conflict_angles_deg,
    conflict_types,
    find_encounters,
    pair_conflict_angles_deg,
    post_encroachment_times,
    post_encroachment_times_reference,
)
from risknet.frame import KIND_LABELS


@contextlib.contextmanager
def _module_values(**values):
    """The encounters module's constants set to ``values`` for the block."""
    saved = {name: getattr(encounters_module, name) for name in values}
    for name, value in values.items():
        setattr(encounters_module, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(encounters_module, name, value)


# the compiled PET used by runs, and the KD-tree definition it must equal
def pet_in_short_slabs(agents, vocabulary, encounters, params):
    """The compiled PET with time slabs far shorter than the trajectories and than
    pet_max (a run's are 10 s): each point must still meet every earlier partner."""
    with _module_values(PET_SLAB_S=0.35):
        return post_encroachment_times(agents, vocabulary, encounters, params)


def pet_in_narrow_strips(agents, vocabulary, encounters, params):
    """The compiled PET in short slabs, each cut into strips of x of a few points (a
    run's hold 65,536): a touch must be found whichever side of a cut its points lie."""
    with _module_values(PET_SLAB_S=0.35, PET_STRIP_POINTS=5):
        return post_encroachment_times(agents, vocabulary, encounters, params)


PETS = pytest.mark.parametrize(
    "pet_of",
    [post_encroachment_times, pet_in_short_slabs, pet_in_narrow_strips,
     post_encroachment_times_reference],
)  # fmt: skip


def tracked_encounters(pairs, vocabulary, step_length, params):
    """``find_encounters`` done the run-time way: the pairs fed step by step to a tracker
    (codes in first-seen order, B before A, so they do not sort like the ids)."""
    codes = {"B": 0, "A": 1}
    rows = pairs.to_pandas()
    tracker = EncounterTracker(step_length, params)
    kinds = {k: i for i, k in enumerate(KIND_LABELS)}
    for _, step in rows.groupby("step", sort=True):
        tracker.update(
            float(step.time.iloc[0]),
            step.ego_id.map(codes).to_numpy(),
            step.other_id.map(codes).to_numpy(),
            step.ego_kind.map(kinds).to_numpy(),
            step.other_kind.map(kinds).to_numpy(),
            {c: step[c].to_numpy(np.float32) for c in MEASURES},
        )
    return pd.DataFrame(tracker.result(np.array(["B", "A"], dtype=object)))


def tracked_in_groups(pairs, vocabulary, step_length, params):
    """The same, the way the run's Parquet sink feeds it: several steps at a time
    (``update_steps``), here 3 per call so that calls begin and end inside encounters,
    with an empty step among them."""
    codes = {"B": 0, "A": 1}
    rows = pairs.to_pandas()
    tracker = EncounterTracker(step_length, params)
    kinds = {k: i for i, k in enumerate(KIND_LABELS)}
    chunks = [{
        "time": step.time.to_numpy(np.float64),
        "ego_id": step.ego_id.map(codes).to_numpy(),
        "other_id": step.other_id.map(codes).to_numpy(),
        "ego_kind": step.ego_kind.map(kinds).to_numpy(np.int8),
        "other_kind": step.other_kind.map(kinds).to_numpy(np.int8),
        **{c: step[c].to_numpy(np.float32) for c in MEASURES},
    } for _, step in rows.groupby("step", sort=True)]  # fmt: skip
    if chunks:
        chunks.insert(1, {k: v[:0] for k, v in chunks[0].items()})
    for k in range(0, len(chunks), 3):
        tracker.update_steps(chunks[k : k + 3])
    return pd.DataFrame(tracker.result(np.array(["B", "A"], dtype=object)))


MEASURES = ("distance", "ttc", "ttc_2d", "field", "drac", "rss_lon_margin", "rss_lat_margin")
GROUPERS = pytest.mark.parametrize(
    "group", [find_encounters, tracked_encounters, tracked_in_groups]
)


def crossing_agents():
    # A drives east along y = 0 at 10 m/s from x = -20 (centre at x = 0 at t = 2 s);
    # B drives north along x = 0 at 10 m/s from y = -35 (at y = 0 at t = 3.5 s).
    # Both 1.8 m wide, sampled every 0.1 s for 6 s.
    t = np.round(np.arange(0, 61) * 0.1, 10)
    n = t.size
    return pa.table({
        "time": np.concatenate([t, t]),
        "agent_id": ["A"] * n + ["B"] * n,
        "x": np.concatenate([10 * t - 20, np.zeros(n)]),
        "y": np.concatenate([np.zeros(n), 10 * t - 35]),
        "width": np.full(2 * n, 1.8),
    })  # fmt: skip


def pairs_for(windows, ids=("A", "B")):
    """Pairs rows (both orders) for every step inside the given (start, end) windows."""
    rows = []
    for start, end in windows:
        for k in range(int(round(start * 10)), int(round(end * 10)) + 1):
            for ego, other in (ids, ids[::-1]):
                rows.append(
                    dict(
                        step=k,
                        time=k / 10,
                        ego_id=ego,
                        other_id=other,
                        ego_kind="car",
                        other_kind="bicycle" if ego == "A" else "car",
                        distance=10.0,
                        ttc=np.nan,
                        ttc_2d=4.0 - k / 100,
                        field=k * 1.0,
                        drac=np.nan,
                        rss_lon_margin=1.0,
                        rss_lat_margin=-k / 10,
                    )
                )
    return pa.Table.from_pylist(rows)


@PETS
def test_pet_of_a_crossing(pet_of):
    agents = crossing_agents()
    vocab = np.array(["A", "B"])
    enc = find_encounters(pairs_for([(0.0, 6.0)]), vocab, 0.1, EncounterParams())
    assert len(enc) == 1
    # Footprints are discs of the widths: they touch the same spot when the
    # centres are within 1.8 m. Sampled at 1 m steps (10 m/s x 0.1 s), the
    # closest such positions in time are A at (1, 0) at t = 2.1 s and B at
    # (0, -1) at t = 3.4 s: PET = 1.3 s (the centre-line gap would be 1.5 s).
    pet = pet_of(agents, vocab, enc, EncounterParams())
    assert pet == pytest.approx([1.3])


@PETS
def test_pet_after_a_stretch_without_agents(pet_of):
    # C alone at t = 0, then nobody for a minute (slabs with no points at all), then
    # the crossing of test_pet_of_a_crossing, 60 s later
    crossing = crossing_agents().to_pydict()
    agents = pa.table({
        "time": [0.0] + [t + 60.0 for t in crossing["time"]],
        "agent_id": ["C"] + crossing["agent_id"],
        "x": [500.0] + crossing["x"],
        "y": [500.0] + crossing["y"],
        "width": [1.8] + crossing["width"],
    })  # fmt: skip
    vocab = np.array(["A", "B", "C"])
    pairs = pairs_for([(60.0, 66.0)])
    enc = find_encounters(pairs, vocab, 0.1, EncounterParams())
    assert len(enc) == 1
    assert pet_of(agents, vocab, enc, EncounterParams()) == pytest.approx([1.3])


@PETS
def test_pet_is_nan_when_paths_never_touch_and_zero_for_a_collision(pet_of):
    agents = crossing_agents()
    table = agents.to_pydict()
    # Make B drive beside A, 5 m to its left: the paths never come within 1.8 m.
    n = len(table["x"]) // 2
    table["x"] = table["x"][:n] * 2
    table["y"] = table["y"][:n] + [5.0] * n
    far = pa.table(table)
    vocab = np.array(["A", "B"])
    enc = find_encounters(pairs_for([(0.0, 6.0)]), vocab, 0.1, EncounterParams())
    assert np.isnan(pet_of(far, vocab, enc, EncounterParams())).all()
    # Start B 0.5 s earlier: both centres at the origin at t = 2 s.
    table = agents.to_pydict()
    table["y"] = table["y"][:n] + [y + 15.0 for y in table["y"][n:]]
    crash = pa.table(table)
    assert pet_of(crash, vocab, enc, EncounterParams()) == pytest.approx([0.0])


@GROUPERS
def test_encounter_grouping_and_extremes(group):
    pairs = pairs_for([(0.0, 1.0), (5.0, 5.5)])  # a 4 s pause: two encounters
    enc = group(pairs, np.array(["A", "B"]), 0.1, EncounterParams(gap_s=2.0))
    assert len(enc) == 2
    first, second = enc.iloc[0], enc.iloc[1]
    assert (first.start_time, first.end_time, first.steps) == (0.0, 1.0, 11)
    assert (second.start_time, second.end_time, second.steps) == (5.0, 5.5, 6)
    assert second.max_field == pytest.approx(55.0)
    assert second.min_ttc_2d == pytest.approx(4.0 - 0.55)
    assert np.isnan(first.min_ttc)  # never a follower pair
    assert second.min_rss_lat_margin == pytest.approx(-5.5)
    assert (first.agent_a, first.agent_b) == ("A", "B")
    assert {first.kind_a, first.kind_b} == {"car", "bicycle"}
    merged = group(pairs, np.array(["A", "B"]), 0.1, EncounterParams(gap_s=5.0))
    assert len(merged) == 1
    # a pause of just over gap_s + half a step splits; one just under does not
    split = group(pairs_for([(0.0, 1.0), (3.1, 3.5)]), np.array(["A", "B"]), 0.1,
                  EncounterParams(gap_s=2.0))  # fmt: skip
    joined = group(pairs_for([(0.0, 1.0), (3.0, 3.5)]), np.array(["A", "B"]), 0.1,
                   EncounterParams(gap_s=2.0))  # fmt: skip
    assert (len(split), len(joined)) == (2, 1)


def heading_agents(heading_b):
    """Agents A and B every 0.1 s for 1 s: A heads east, B as ``heading_b(t)`` [rad]."""
    t = np.round(np.arange(0, 11) * 0.1, 10)
    return pa.table({
        "time": np.concatenate([t, t]),
        "agent_id": ["A"] * t.size + ["B"] * t.size,
        "heading": np.concatenate([np.zeros(t.size), [heading_b(x) for x in t]]),
    })  # fmt: skip


@GROUPERS
def test_conflict_type_from_the_headings_at_the_critical_step(group):
    vocab = np.array(["A", "B"])
    # B turns across A's path only at t = 1.0 s, the step of the minimum 2-D TTC
    agents = heading_agents(lambda t: np.pi / 2 if t > 0.95 else 0.1)
    pairs = pairs_for([(0.0, 1.0)])  # ttc_2d falls every step: its minimum is at t = 1.0
    enc = group(pairs, vocab, 0.1, EncounterParams())
    assert enc["_critical_time"].tolist() == [pytest.approx(1.0)]
    assert conflict_types(agents, vocab, enc).tolist() == ["crossing"]
    # never a finite 2-D TTC: the first step of the minimum distance (constant: t = 0)
    never = pairs.set_column(
        pairs.schema.get_field_index("ttc_2d"), "ttc_2d", pa.array(np.full(22, np.inf))
    )
    enc = group(never, vocab, 0.1, EncounterParams())
    assert enc["_critical_time"].tolist() == [pytest.approx(0.0)]
    assert conflict_types(agents, vocab, enc).tolist() == ["rear-end"]
    # 45 degrees at the critical step: a lane change; no agents row then: unknown
    turned = heading_agents(lambda t: np.radians(-45) if t > 0.95 else 0.0)
    enc = group(pairs, vocab, 0.1, EncounterParams())
    assert conflict_types(turned, vocab, enc).tolist() == ["lane-change"]
    assert conflict_types(turned.slice(0, 10), vocab, enc).tolist() == [None]


def test_pair_conflict_angles_are_those_of_the_gathered_headings():
    rng = np.random.default_rng(11)
    heading = np.append(rng.uniform(-np.pi, np.pi, 300), np.nan)  # one agent unknown
    i, j = (rng.integers(0, heading.size, 5000).astype(np.int32) for _ in range(2))
    angles = pair_conflict_angles_deg(i, j, heading)
    assert np.array_equal(angles, conflict_angles_deg(heading[i], heading[j]), equal_nan=True)
    assert np.isnan(angles[(i == 300) | (j == 300)]).all() and np.isfinite(angles).sum() > 4000
    with pytest.raises(ValueError, match="over 301 headings"):
        pair_conflict_angles_deg(np.array([301], np.int32), np.array([0], np.int32), heading)
    with pytest.raises(ValueError, match="negative"):
        pair_conflict_angles_deg(np.array([-1], np.int32), np.array([0], np.int32), heading)
    with pytest.raises(ValueError, match="shapes"):
        pair_conflict_angles_deg(np.zeros(2, np.int32), np.zeros(3, np.int32), heading)


def test_ssam_conflict_angles():
    angles = conflict_angles_deg(np.radians([350.0, 0.0, 90.0, 0.0]), np.radians([10, 180, 0, 0]))
    assert angles == pytest.approx([20.0, 180.0, 90.0, 0.0])
    # an agent's unknown heading: no angle, so no type
    assert np.isnan(conflict_angles_deg(np.array([np.nan, 0.0]), np.array([0.0, np.nan]))).all()
    with pytest.raises(ValueError, match="equal 1-D"):
        conflict_angles_deg(np.zeros(3), np.zeros(2))
    types = classify_conflict_angles(np.array([29.9, 30.0, 85.0, 85.1, 180.0, np.nan])).tolist()
    assert types == ["rear-end", "lane-change", "lane-change", "crossing", "crossing", None]
    # the same bits in either order: a run finds the angle from whichever row comes first
    a, b = np.random.default_rng(5).uniform(-np.pi, np.pi, (2, 1000))
    assert np.array_equal(conflict_angles_deg(a, b), conflict_angles_deg(b, a))


def streamed_scene():
    """Six road users every 0.1 s for 20 s: A east along y = 0; C following it 2 s
    behind; B north across A's path 2.4 s after it; D west, 2 m beside them, from
    t = 4 s; E a pedestrian crossing diagonally; F parked off the road until it
    drives A's path 0.8 s behind A from t = 5.1 s. Pairs are scored (both orders)
    within 25 m, but A and B only from 8 s to 9 s (after both crossed: the encounter
    begins after the touch that gives its PET) and A and F only from 1 s to 1.5 s
    (F's touches come more than pet_max after that encounter ended)."""
    t = np.round(np.arange(0, 201) * 0.1, 10)
    f_drives = t >= 5.1
    paths = {  # x, y, heading, width, from
        "A": (10 * t - 50, 0 * t, 0.0, 1.8, 0.0),
        "C": (10 * t - 70, 0 * t + 0.4, 0.0, 2.0, 0.0),
        "B": (0 * t, 8 * t - 60, np.pi / 2, 1.8, 0.0),
        "D": (-9 * t + 80, 0 * t - 2.0, np.pi, 2.5, 4.0),
        "E": (1.4 * t - 12, 1.4 * t - 12, np.pi / 4, 0.7, 0.0),
        "F": (np.where(f_drives, 10 * (t - 0.8) - 50, 0.0), np.where(f_drives, 0.0, 100.0),
              0.0, 1.8, 0.0),
    }  # fmt: skip
    only = {("A", "B"): (8.0, 9.0), ("A", "F"): (1.0, 1.5)}
    agents = {"time": [], "agent_id": [], "x": [], "y": [], "width": [], "heading": []}
    steps = []
    for k, now in enumerate(t):
        here = [(a, p[0][k], p[1][k], p[2], p[3]) for a, p in paths.items() if now >= p[4]]
        for a, x, y, h, w in here:
            for name, value in zip(agents, (now, a, x, y, w, h), strict=True):
                agents[name].append(value)
        steps.append((k, now, here))
    pairs = []
    for k, now, here in steps:
        for ego, x1, y1, *_ in here:
            for other, x2, y2, *_ in here:
                d = float(np.hypot(x1 - x2, y1 - y2))
                window = only.get((min(ego, other), max(ego, other)))
                scored = d <= 25.0 and "F" not in (ego, other) if window is None else (
                    window[0] - 1e-9 <= now <= window[1] + 1e-9)  # fmt: skip
                if ego != other and scored:
                    pairs.append(dict(
                        step=k, time=now, ego_id=ego, other_id=other, ego_kind="car",
                        other_kind="car", distance=d, ttc=np.nan,
                        ttc_2d=d / 10 if abs(y1 - y2) < 3 else np.inf, field=100 / d,
                        drac=np.nan, rss_lon_margin=d - 5, rss_lat_margin=abs(y1 - y2) - 1,
                    ))  # fmt: skip
    return pa.table(agents), pa.Table.from_pylist(pairs)


@pytest.mark.parametrize("strip_points", [1 << 16, 7])
def test_pet_and_conflict_types_found_as_the_run_goes(monkeypatch, strip_points):
    """The tracker fed as a run's sink feeds it (pairs with their conflict angles, the
    agents' points, in row groups of a few steps) finds the PET and conflict types that
    the reference path computes from the stored tables afterwards, and most of it
    before the end; also with each slab cut into strips of a few points."""
    monkeypatch.setattr(encounters_module, "PET_SLAB_S", 0.5)
    monkeypatch.setattr(encounters_module, "PET_STRIP_POINTS", strip_points)
    params = EncounterParams(gap_s=1.0, pet_max_s=3.0)
    agents, pairs = streamed_scene()
    vocab = np.array(["F", "E", "D", "C", "B", "A"], dtype=object)  # codes unlike string order
    codes = {word: n for n, word in enumerate(vocab)}

    words = np.sort(vocab)  # the reference's codes follow string order
    expected = find_encounters(pairs, words, 0.1, params)
    expected["pet"] = post_encroachment_times_reference(agents, words, expected, params)
    expected["conflict_type"] = conflict_types(agents, words, expected)
    assert expected["pet"].notna().sum() >= 4
    pet_of = {(r.agent_a, r.agent_b): r.pet for r in expected.itertuples()}
    assert pet_of["A", "B"] == pytest.approx(2.3) and pet_of["A", "F"] == pytest.approx(0.7)
    assert set(expected["conflict_type"]) == set(encounters_module.CONFLICT_TYPES)

    tracker = EncounterTracker(0.1, params)
    a, p = agents.to_pandas(), pairs.to_pandas()
    group_steps, final_before_end = 3, []
    for lo in range(0, 201, group_steps):
        agent_chunks, pair_chunks = [], []
        for k in range(lo, min(lo + group_steps, 201)):
            now = round(k * 0.1, 10)
            here = a[a.time == now].reset_index(drop=True)
            rows = p[p.step == k]
            row_of = {agent: n for n, agent in enumerate(here.agent_id)}
            agent_chunks.append({
                "time": here.time.to_numpy(), "agent_id": here.agent_id.map(codes).to_numpy(),
                "x": here.x.to_numpy(), "y": here.y.to_numpy(), "width": here.width.to_numpy(),
            })  # fmt: skip
            pair_chunks.append({
                "time": rows.time.to_numpy(), "ego_id": rows.ego_id.map(codes).to_numpy(),
                "other_id": rows.other_id.map(codes).to_numpy(),
                "ego_kind": np.zeros(len(rows), np.int32),
                "other_kind": np.zeros(len(rows), np.int32),
                **{c: rows[c].to_numpy(np.float32) for c in MEASURES},
                "_angle": conflict_angles_deg(
                    here.heading.to_numpy()[rows.ego_id.map(row_of).to_numpy()],
                    here.heading.to_numpy()[rows.other_id.map(row_of).to_numpy()],
                ),
            })  # fmt: skip
        tracker.add_points(agent_chunks)  # the sink writes a step's agents before its pairs
        tracker.update_steps(pair_chunks)
        final_before_end.append(tracker.pet_until)
    assert final_before_end[-1] >= 15.0  # the slabs were computed as the run went
    tracker.finish_pet()
    got = pd.DataFrame(tracker.result(vocab, release=True))
    got["conflict_type"] = encounters_module.classify_conflict_angles(got["_critical_angle"])
    keys = ["agent_a", "agent_b", "start_time"]
    got = got.sort_values(keys).reset_index(drop=True)
    expected = expected.sort_values(keys).reset_index(drop=True)
    assert got[keys].values.tolist() == expected[keys].values.tolist()
    np.testing.assert_array_equal(got["pet"].to_numpy(), expected["pet"].to_numpy())
    assert got["conflict_type"].tolist() == expected["conflict_type"].tolist()


def test_tracker_equals_find_encounters_while_its_table_grows_and_reuses_slots():
    """Thousands of pairs, each scored in bursts with pauses (encounters that close
    after each call, reopen within a call, and begin in one call and end in another),
    fed in calls of 1 to 7 steps: the open encounters' table has to double several
    times from its first 1,024 slots and to reuse the slots of closed ones, and the
    encounters must still be ``find_encounters``' bit for bit."""
    rng = np.random.default_rng(7)
    n_agents, n_pairs, steps, step_length = 400, 6_000, 120, 0.1
    params = EncounterParams(gap_s=0.5)
    ego = rng.integers(0, n_agents, n_pairs)
    other = (ego + rng.integers(1, n_agents, n_pairs)) % n_agents
    # each pair is in one of three phases of a 2.4 s cycle, scored in 2 of them
    phase = rng.integers(0, 3, n_pairs)
    vocab = np.array([f"v{k:03d}" for k in rng.permutation(n_agents)], dtype=object)
    chunks, table = [], []
    for k in range(steps):
        on = np.flatnonzero((k // 8 + phase) % 3 != 0)
        on = on[rng.random(on.size) < 0.97]  # a missed step here and there, within the gap
        flip = rng.random(on.size) < 0.5
        e, o = np.where(flip, other[on], ego[on]), np.where(flip, ego[on], other[on])
        e, o = np.concatenate([e, o[::2]]), np.concatenate([o, e[::2]])  # some both ways
        values = {c: rng.choice([1.0, 2.0, 3.0, np.nan], e.size).astype(np.float32)
                  for c in MEASURES}  # fmt: skip
        time = round(k * step_length, 10)
        chunks.append({"time": np.full(e.size, time), "ego_id": e, "other_id": o,
                       "ego_kind": np.zeros(e.size, np.int8),
                       "other_kind": np.ones(e.size, np.int8), **values})  # fmt: skip
        table.append(pa.table({
            "step": np.full(e.size, k), "time": np.full(e.size, time),
            "ego_id": vocab[e], "other_id": vocab[o],
            "ego_kind": np.full(e.size, KIND_LABELS[0]),
            "other_kind": np.full(e.size, KIND_LABELS[1]), **values,
        }))  # fmt: skip
    tracker = EncounterTracker(step_length, params)
    lo, sizes = 0, [1, 7, 3, 5, 2]
    while lo < steps:
        tracker.update_steps(chunks[lo : lo + sizes[lo % len(sizes)]])
        lo += sizes[lo % len(sizes)]
    assert tracker._index_keys.size >= 8 * 1024 and tracker._rows.shape[0] >= 4 * 1024  # grew
    # the run writes the table in slices: together they are the whole, in id order
    slices = list(tracker.result_slices(vocab, rows=4_001))
    whole = tracker.result(vocab, release=True)
    assert len(slices) == -(-len(whole["encounter_id"]) // 4_001) > 2
    for name, column in whole.items():
        np.testing.assert_array_equal(np.concatenate([s[name] for s in slices]), column)
    got = pd.DataFrame(whole)
    words = np.sort(vocab)
    expected = find_encounters(pa.concat_tables(table), words, step_length, params)
    assert len(expected) > 2 * n_pairs  # most pairs had several encounters
    keys = ["agent_a", "agent_b", "start_time"]
    got = got.sort_values(keys).reset_index(drop=True)
    expected = expected.sort_values(keys).reset_index(drop=True)
    columns = [*keys, "end_time", "steps", "kind_a", "kind_b", "min_distance", "min_ttc",
               "min_ttc_2d", "max_field", "max_drac", "min_rss_lon_margin",
               "min_rss_lat_margin", "_critical_time"]  # fmt: skip
    pd.testing.assert_frame_equal(got[columns], expected[columns], check_dtype=False)
