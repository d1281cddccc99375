"""Training and evaluation samples for the trajectory predictor, from an ``agents`` dataset.

The reader takes a dataset root (``ROOT/agents/scenario=S/run=R/*.parquet``,
``ROOT/runs.parquet``, optionally ``ROOT/events/...``) and needs only pyarrow:
``risknet`` never imports the simulator side.

What a sample is (paper eq. 12-13, MTP-GO's data conventions):

- every run is resampled to 5 Hz (``DT`` = 0.2 s: the steps whose time is a
  multiple of 0.2 s; a run recorded at 0.2 s is used as is);
- a *scene* is one prediction time t of one run: every agent present at t is a
  node; each node gets up to ``MAX_NEIGHBOURS`` = 10 neighbours, the nearest
  agents present at t within the family's radius (``FAMILIES``);
- each node carries its history window of ``MAX_HISTORY`` = 15 steps ending at
  t (3 s; highways use the last 10 = 2 s and the rest is masked); a step where
  the agent is absent (it appeared or left mid-window) has ``present = 0`` and
  is skipped by the encoder, never zero-filled without the mask;
- the *targets* of a scene are the nodes present at t and at every one of the
  25 future steps (5 s); only their own future positions are labels, and
  nothing about the future (not even who is present) reaches the model;
- features are formed per edge in the receiving node's frame (origin at its
  position at t, x along its heading at t): relative x, y, vx, vy, ax, ay,
  cos/sin of the relative heading, offset from the lane centre where known
  (with a known flag), the agent kind (one-hot) and a presence flag.

Offset from the lane centre: the ``agents`` table has no lateral lane position,
so it is derived where it is well defined. For every lane of a run the agents'
positions on it are fitted with a straight line (principal axis); a lane at
least 30 m long whose points lie within 1 m of that line (90th percentile) is
straight (the highway, the intersection's arms) and its agents get the signed
distance to the line (left positive). Curved and junction-internal lanes are
"unknown" (flag 0, value 0). A ``lane_offset`` column, if a dataset has one,
is used instead.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from risknet.frame import KIND_LABELS

DT = 0.2  # [s] the predictor's time step (5 Hz)
HORIZON = 25  # future steps (5 s)
MAX_HISTORY = 15  # history steps kept per node (3 s); shorter families mask the front
MAX_NEIGHBOURS = 10
N_KINDS = len(KIND_LABELS)
FAMILY_NAMES = ("highway", "intersection", "roundabout")


@dataclass(frozen=True)
class FamilyConfig:
    history_steps: int  # steps of history used (5 Hz)
    radius_m: float  # neighbours within this distance at the prediction time
    same_direction: bool  # only neighbours heading within 90 deg (separated carriageways)
    bandwidth_m: float  # edge weight exp(-(d / bandwidth)^2)


#: highway: 2 s of history and same-direction neighbours within 100 m (MTP-GO uses
#: 300 m on highD; our recorded segment is 420 m long and 10 neighbours within
#: 100 m cover the adjacent lanes in dense traffic); intersection and roundabout:
#: 3 s and any agent within 50 m (MTP-GO's rounD/inD setting).
FAMILIES: dict[str, FamilyConfig] = {
    "highway": FamilyConfig(10, 100.0, True, 50.0),
    "intersection": FamilyConfig(15, 50.0, False, 25.0),
    "roundabout": FamilyConfig(15, 50.0, False, 25.0),
}
DEFAULT_FAMILY = FamilyConfig(15, 50.0, False, 25.0)

# raw per-node-step channels kept in a Scene (world frame)
RAW = ("x", "y", "vx", "vy", "ax", "ay", "heading", "lane_offset", "lane_known", "present")
R_X, R_Y, R_VX, R_VY, R_AX, R_AY, R_HEAD, R_LOFF, R_LKNOWN, R_PRESENT = range(len(RAW))


#: replayed recordings (``risknet replay``: scenario ``replay-<format>``) belong to the
#: family their dataset was recorded in: highD and exiD on highways, inD at
#: intersections, rounD at roundabouts
REPLAY_FAMILIES = {
    "replay-highd": "highway",
    "replay-exid": "highway",
    "replay-ind": "intersection",
    "replay-round": "roundabout",
}


def family_config(name: str) -> FamilyConfig:
    return FAMILIES.get(REPLAY_FAMILIES.get(name, name), DEFAULT_FAMILY)


def family_index(name: str) -> int:
    name = REPLAY_FAMILIES.get(name, name)
    return FAMILY_NAMES.index(name) if name in FAMILY_NAMES else len(FAMILY_NAMES)


class DatasetError(ValueError):
    """A dataset folder that cannot be read as predictor data (one line)."""


# -- one run as dense [T, A] tracks -----------------------------------------
@dataclass
class RunTracks:
    """One run at 5 Hz: arrays ``[T, A]`` (time x agent), ``present`` marks valid cells."""

    run_id: str
    family: str
    seed: int
    times: np.ndarray  # [T] s
    agent_ids: np.ndarray  # [A] str
    kind: np.ndarray  # [A] int
    data: np.ndarray  # [T, A, len(RAW)] float32
    events: list[tuple[str, float, float]] = field(default_factory=list)  # actor, start, end

    @property
    def present(self) -> np.ndarray:
        return self.data[..., R_PRESENT] > 0.5


def _lane_offsets(df) -> tuple[np.ndarray, np.ndarray]:
    """Signed offset from the fitted lane centre line, and a known flag, per row."""
    offset = np.zeros(len(df), dtype=np.float64)
    known = np.zeros(len(df), dtype=bool)
    if "lane_offset" in df.columns:
        vals = df["lane_offset"].to_numpy(dtype=np.float64)
        ok = np.isfinite(vals)
        offset[ok] = vals[ok]
        return offset, ok
    lanes = df["lane"].astype(str).to_numpy()
    xy = df[["x", "y"]].to_numpy(dtype=np.float64)
    head = df["heading"].to_numpy(dtype=np.float64)
    codes, inverse = np.unique(lanes, return_inverse=True)
    for k, lane in enumerate(codes):
        if lane in ("", "-1", "None", "nan"):
            continue
        rows = np.flatnonzero(inverse == k)
        if rows.size < 20:
            continue
        pts = xy[rows]
        centre = pts.mean(axis=0)
        cov = np.cov((pts - centre).T)
        evals, evecs = np.linalg.eigh(cov)
        axis = evecs[:, 1]
        # orient the axis with the traffic on the lane
        mean_dir = np.array([np.cos(head[rows]).mean(), np.sin(head[rows]).mean()])
        if axis @ mean_dir < 0:
            axis = -axis
        rel = pts - centre
        along = rel @ axis
        normal = np.array([-axis[1], axis[0]])  # left of the direction of travel
        across = rel @ normal
        if along.max() - along.min() < 30.0 or np.quantile(np.abs(across), 0.9) > 1.0:
            continue  # curved, junction-internal or too short: unknown
        offset[rows] = across
        known[rows] = True
    return offset, known


def tracks_from_frame(df, run_id: str, family: str, seed: int) -> RunTracks:
    """Pivot one run's agents rows (pandas) into 5 Hz tracks."""
    times_all = df["time"].to_numpy(dtype=np.float64)
    tick = np.round(times_all / DT)
    on_grid = np.abs(times_all - tick * DT) < 1e-3
    loff, lknown = _lane_offsets(df)
    df = df.loc[on_grid]
    loff, lknown, tick = loff[on_grid], lknown[on_grid], tick[on_grid].astype(np.int64)
    if len(df) == 0:
        raise DatasetError(f"run {run_id}: no steps on the 0.2 s grid")
    t0 = tick.min()
    t_idx = tick - t0
    ids = df["agent_id"].astype(str).to_numpy()
    agent_ids, a_idx = np.unique(ids, return_inverse=True)
    kinds_txt = df["kind"].astype(str).to_numpy()
    kind_map = {label: i for i, label in enumerate(KIND_LABELS)}
    kind = np.zeros(agent_ids.shape[0], dtype=np.int64)
    kind[a_idx] = [kind_map.get(k, 0) for k in kinds_txt]
    n_t = int(t_idx.max()) + 1
    data = np.zeros((n_t, agent_ids.shape[0], len(RAW)), dtype=np.float32)
    for col, ch in (("x", R_X), ("y", R_Y), ("vx", R_VX), ("vy", R_VY), ("heading", R_HEAD)):
        data[t_idx, a_idx, ch] = df[col].to_numpy(dtype=np.float64)
    data[t_idx, a_idx, R_LOFF] = loff
    data[t_idx, a_idx, R_LKNOWN] = lknown
    data[t_idx, a_idx, R_PRESENT] = 1.0
    # acceleration: backward difference of the velocity at 5 Hz where the previous
    # step exists, else the recorded longitudinal accel along the heading
    accel = df["accel"].to_numpy(dtype=np.float64)
    head = data[t_idx, a_idx, R_HEAD]
    data[t_idx, a_idx, R_AX] = accel * np.cos(head)
    data[t_idx, a_idx, R_AY] = accel * np.sin(head)
    pres = data[..., R_PRESENT] > 0.5
    both = pres[1:] & pres[:-1]
    for ch_v, ch_a in ((R_VX, R_AX), (R_VY, R_AY)):
        diff = (data[1:, :, ch_v] - data[:-1, :, ch_v]) / DT
        data[1:, :, ch_a] = np.where(both, diff, data[1:, :, ch_a])
    times = (np.arange(n_t) + t0) * DT
    return RunTracks(run_id, family, int(seed), times, agent_ids, kind, data)


# -- scenes --------------------------------------------------------------------
@dataclass
class SceneSet:
    """Many scenes, nodes concatenated; index arrays point into the concatenation.

    Per node (``[M]`` = all nodes of all scenes): ``raw [M, 15, len(RAW)]``
    (world frame), ``kind``, ``neighbours [M, 1 + 10]`` (slot 0 is the node itself,
    -1 = none; global node indices), ``bandwidth``, ``family``. Per scene:
    ``node_start [S+1]``. Per target (``[B]``): ``target_node``, ``future [B, 25, 2]``
    (world frame), ``target_scene``, ``event`` (the target is the actor of a fired
    event and t lies in the event's window), ``regular`` (the scene is on the
    regular sampling grid, not an extra event-window scene).
    """

    raw: np.ndarray
    kind: np.ndarray
    neighbours: np.ndarray
    bandwidth: np.ndarray
    family: np.ndarray
    node_start: np.ndarray
    target_node: np.ndarray
    future: np.ndarray
    target_scene: np.ndarray
    event: np.ndarray
    regular: np.ndarray
    scene_run: list[str] = field(default_factory=list)
    scene_time: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_scenes(self) -> int:
        return int(self.node_start.shape[0] - 1)

    @property
    def n_targets(self) -> int:
        return int(self.target_node.shape[0])

    def target_family(self) -> np.ndarray:
        return self.family[self.target_node]

    def subset_scenes(self, scenes: np.ndarray) -> SceneSet:
        """The given scenes (indices), renumbered, as a new SceneSet (a batch)."""
        scenes = np.asarray(scenes, dtype=np.int64)
        starts, ends = self.node_start[scenes], self.node_start[scenes + 1]
        counts = ends - starts
        node_idx = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends, strict=True)])
        new_start = np.concatenate([[0], np.cumsum(counts)])
        remap = np.full(self.raw.shape[0], -1, dtype=np.int64)
        remap[node_idx] = np.arange(node_idx.shape[0])
        nb = self.neighbours[node_idx]
        nb = np.where(nb >= 0, remap[np.maximum(nb, 0)], -1)
        scene_of_target = self.target_scene
        order = np.argsort(scene_of_target, kind="stable")
        tsel = []
        scene_pos = {int(s): k for k, s in enumerate(scenes)}
        # targets of the selected scenes, in scene order
        lo = np.searchsorted(scene_of_target[order], scenes, side="left")
        hi = np.searchsorted(scene_of_target[order], scenes, side="right")
        for a, b in zip(lo, hi, strict=True):
            tsel.append(order[a:b])
        t_idx = np.concatenate(tsel) if tsel else np.zeros(0, dtype=np.int64)
        return SceneSet(
            raw=self.raw[node_idx],
            kind=self.kind[node_idx],
            neighbours=nb,
            bandwidth=self.bandwidth[node_idx],
            family=self.family[node_idx],
            node_start=new_start,
            target_node=remap[self.target_node[t_idx]],
            future=self.future[t_idx],
            target_scene=np.array(
                [scene_pos[int(s)] for s in self.target_scene[t_idx]], dtype=np.int64
            ),
            event=self.event[t_idx],
            regular=self.regular[t_idx],
            scene_run=[self.scene_run[int(s)] for s in scenes] if self.scene_run else [],
            scene_time=self.scene_time[scenes] if self.scene_time.size else np.zeros(0),
        )

    def subset_targets(self, mask: np.ndarray) -> SceneSet:
        """The same nodes with only the targets where ``mask`` holds."""
        m = np.asarray(mask, dtype=bool)
        return SceneSet(
            self.raw, self.kind, self.neighbours, self.bandwidth, self.family, self.node_start,
            self.target_node[m], self.future[m], self.target_scene[m], self.event[m],
            self.regular[m], self.scene_run, self.scene_time,
        )  # fmt: skip


def concat_scenesets(sets: list[SceneSet]) -> SceneSet:
    sets = [s for s in sets if s.n_scenes]
    if not sets:
        return empty_sceneset()
    node_off = np.cumsum([0] + [s.raw.shape[0] for s in sets])
    scene_off = np.cumsum([0] + [s.n_scenes for s in sets])
    return SceneSet(
        raw=np.concatenate([s.raw for s in sets]),
        kind=np.concatenate([s.kind for s in sets]),
        neighbours=np.concatenate(
            [
                np.where(s.neighbours >= 0, s.neighbours + o, -1)
                for s, o in zip(sets, node_off[:-1], strict=True)
            ]
        ),
        bandwidth=np.concatenate([s.bandwidth for s in sets]),
        family=np.concatenate([s.family for s in sets]),
        node_start=np.concatenate(
            [[0]] + [s.node_start[1:] + o for s, o in zip(sets, node_off[:-1], strict=True)]
        ),
        target_node=np.concatenate(
            [s.target_node + o for s, o in zip(sets, node_off[:-1], strict=True)]
        ),
        future=np.concatenate([s.future for s in sets]),
        target_scene=np.concatenate(
            [s.target_scene + o for s, o in zip(sets, scene_off[:-1], strict=True)]
        ),
        event=np.concatenate([s.event for s in sets]),
        regular=np.concatenate([s.regular for s in sets]),
        scene_run=[r for s in sets for r in s.scene_run],
        scene_time=np.concatenate([s.scene_time for s in sets]),
    )


def empty_sceneset() -> SceneSet:
    return SceneSet(
        raw=np.zeros((0, MAX_HISTORY, len(RAW)), np.float32),
        kind=np.zeros(0, np.int64),
        neighbours=np.zeros((0, MAX_NEIGHBOURS + 1), np.int64),
        bandwidth=np.zeros(0, np.float32),
        family=np.zeros(0, np.int64),
        node_start=np.zeros(1, np.int64),
        target_node=np.zeros(0, np.int64),
        future=np.zeros((0, HORIZON, 2), np.float32),
        target_scene=np.zeros(0, np.int64),
        event=np.zeros(0, bool),
        regular=np.zeros(0, bool),
    )


def select_neighbours(
    xy: np.ndarray, heading: np.ndarray, cfg: FamilyConfig, k: int = MAX_NEIGHBOURS
) -> np.ndarray:
    """``[N, 1 + k]`` local indices: self, then the k nearest within the radius, nearest
    first (-1 = none); a grid kernel (``risknet.fast.nearest_neighbours``), linear in N,
    with :func:`select_neighbours_reference` as its definition."""
    from risknet.fast import nearest_neighbours

    xy = np.asarray(xy, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    out = np.empty((xy.shape[0], 1 + k), dtype=np.int64)
    nearest_neighbours(
        np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]),
        np.cos(heading), np.sin(heading), float(cfg.radius_m), bool(cfg.same_direction), out,
    )  # fmt: skip
    return out


def select_neighbours_reference(
    xy: np.ndarray, heading: np.ndarray, cfg: FamilyConfig, k: int = MAX_NEIGHBOURS
) -> np.ndarray:
    """The dense numpy definition of :func:`select_neighbours` (N x N distances); the
    same sets, with ties at the k-th distance broken in no particular order."""
    n = xy.shape[0]
    out = np.full((n, 1 + k), -1, dtype=np.int64)
    out[:, 0] = np.arange(n)
    if n <= 1:
        return out
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    d[d > cfg.radius_m] = np.inf
    if cfg.same_direction:
        d[np.cos(heading[:, None] - heading[None, :]) <= 0.0] = np.inf
    kk = min(k, n - 1)
    idx = np.argpartition(d, kk - 1, axis=1)[:, :kk] if kk < n - 1 else np.argsort(d, axis=1)
    idx = idx[:, :kk]
    dsel = np.take_along_axis(d, idx, axis=1)
    order = np.argsort(dsel, axis=1)
    idx = np.take_along_axis(idx, order, axis=1)
    dsel = np.take_along_axis(dsel, order, axis=1)
    out[:, 1 : 1 + kk] = np.where(np.isfinite(dsel), idx, -1)
    return out


def scene_nodes(raw_window: np.ndarray, cfg: FamilyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Mask the front of a ``[N, 15, C]`` window to the family's history; neighbours at t."""
    raw = raw_window.copy()
    cut = MAX_HISTORY - cfg.history_steps
    if cut > 0:
        raw[:, :cut, :] = 0.0
    last = raw[:, -1]
    nb = select_neighbours(last[:, [R_X, R_Y]].astype(np.float64), last[:, R_HEAD], cfg)
    return raw, nb


def scenes_from_run(
    run: RunTracks,
    stride: int = 5,
    event_stride: int | None = 1,
    min_history: int = 2,
) -> SceneSet:
    """The scenes of one run: every ``stride`` steps, plus every ``event_stride`` steps
    inside event windows (those extra scenes only carry the event actor as target)."""
    cfg = family_config(run.family)
    fam = family_index(run.family)
    present = run.present
    n_t = present.shape[0]
    first_t = MAX_HISTORY - 1
    last_t = n_t - 1 - HORIZON
    if last_t < first_t:
        return empty_sceneset()
    regular_times = set(range(first_t, last_t + 1, stride))
    windows: dict[int, set[int]] = {}
    id_pos = {a: i for i, a in enumerate(run.agent_ids)}
    for actor, start, end in run.events:
        a = id_pos.get(actor)
        if a is None or not np.isfinite(start) or not np.isfinite(end):
            continue
        lo = int(np.ceil((start - run.times[0]) / DT - 1e-6))
        hi = int(np.floor((end - run.times[0]) / DT + 1e-6))
        step = event_stride or stride
        for t in range(max(lo, first_t), min(hi, last_t) + 1):
            if t in regular_times or (t - lo) % step == 0:
                windows.setdefault(t, set()).add(a)
    times = sorted(regular_times | set(windows))
    out = []
    for t in times:
        nodes = np.flatnonzero(present[t])
        hist_ok = present[t - min_history + 1 : t + 1, nodes].all(axis=0)
        nodes = nodes[hist_ok]
        if nodes.size == 0:
            continue
        fut_ok = present[t + 1 : t + 1 + HORIZON, nodes].all(axis=0)
        regular = t in regular_times
        ev_agents = windows.get(t, set())
        is_event = np.array([a in ev_agents for a in nodes], dtype=bool)
        tmask = fut_ok & (np.ones_like(fut_ok) if regular else is_event)
        if not tmask.any():
            continue
        window = np.transpose(run.data[t - MAX_HISTORY + 1 : t + 1, nodes], (1, 0, 2))
        raw, nb = scene_nodes(window, cfg)
        tn = np.flatnonzero(tmask)
        fut = np.transpose(run.data[t + 1 : t + 1 + HORIZON, nodes[tn]][..., [R_X, R_Y]], (1, 0, 2))
        out.append(
            SceneSet(
                raw=raw.astype(np.float32),
                kind=run.kind[nodes],
                neighbours=nb,
                bandwidth=np.full(nodes.size, cfg.bandwidth_m, np.float32),
                family=np.full(nodes.size, fam, np.int64),
                node_start=np.array([0, nodes.size]),
                target_node=tn,
                future=fut.astype(np.float32),
                target_scene=np.zeros(tn.size, np.int64),
                event=is_event[tn],
                regular=np.full(tn.size, regular),
                scene_run=[run.run_id],
                scene_time=np.array([run.times[t]]),
            )
        )
    return concat_scenesets(out)


# -- reading a dataset folder ------------------------------------------------------
def list_runs(root: str | Path) -> list[dict]:
    """``[{run_id, scenario, seed}]`` of a dataset (from runs.parquet, else partitions)."""
    root = Path(root)
    agents = root / "agents"
    if not agents.is_dir():
        raise DatasetError(f"{root}: no agents/ folder (expected a risknet dataset root)")
    seeds: dict[str, int] = {}
    if (root / "runs.parquet").is_file():
        import pyarrow.parquet as pq

        runs = pq.read_table(root / "runs.parquet", columns=["run_id", "seed"]).to_pylist()
        seeds = {r["run_id"]: int(r["seed"]) for r in runs}
    out = []
    for sdir in sorted(agents.glob("scenario=*")):
        for rdir in sorted(sdir.glob("run=*")):
            run_id = rdir.name.removeprefix("run=")
            out.append(
                {
                    "run_id": run_id,
                    "scenario": sdir.name.removeprefix("scenario="),
                    "seed": seeds.get(run_id, -1),
                    "path": rdir,
                }
            )
    if not out:
        raise DatasetError(f"{root}: agents/ holds no runs")
    return out


def _event_windows(root: Path, scenario: str, run_id: str) -> list[tuple[str, float, float]]:
    folder = root / "events" / f"scenario={scenario}" / f"run={run_id}"
    if not folder.is_dir():
        return []
    import pyarrow.dataset as ds

    tab = ds.dataset(folder, format="parquet").to_table().to_pylist()
    out = []
    for row in tab:
        if row.get("status") != "fired" or not row.get("actor"):
            continue
        start = row.get("trigger_time")
        if start is None or not np.isfinite(start):
            start = row.get("start_time")
        end = row.get("end_time")
        if start is None or end is None:
            continue
        out.append((str(row["actor"]), float(start), float(end)))
    return out


def load_run(root: str | Path, run: dict) -> RunTracks:
    import pyarrow.dataset as ds

    cols = ["time", "agent_id", "kind", "x", "y", "vx", "vy", "heading", "accel", "lane"]
    dset = ds.dataset(run["path"], format="parquet")
    if "lane_offset" in dset.schema.names:
        cols.append("lane_offset")
    df = dset.to_table(columns=cols).to_pandas()
    tracks = tracks_from_frame(df, run["run_id"], run["scenario"], run["seed"])
    tracks.events = _event_windows(Path(root), run["scenario"], run["run_id"])
    return tracks


def parse_seeds(text: str | None) -> set[int] | None:
    """'1-12,15' -> {1..12, 15}; None/'' -> None."""
    if not text:
        return None
    seeds: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            if sep:
                seeds.update(range(int(lo), int(hi) + 1))
            else:
                seeds.add(int(part))
        except ValueError:
            raise DatasetError(f"bad seed list {text!r}: expected e.g. 1-12,15") from None
    return seeds


def load_scenes(
    root: str | Path,
    seeds: set[int] | None = None,
    exclude_seeds: set[int] | None = None,
    stride: int = 5,
    event_stride: int | None = 1,
    progress=None,
) -> tuple[SceneSet, list[dict]]:
    """Scenes of every run of ``root`` whose seed is in ``seeds`` (all if None)."""
    runs = list_runs(root)
    if seeds is not None:
        runs = [r for r in runs if r["seed"] in seeds]
    if exclude_seeds:
        runs = [r for r in runs if r["seed"] not in exclude_seeds]
    sets = []
    for k, run in enumerate(runs):
        sets.append(scenes_from_run(load_run(root, run), stride=stride, event_stride=event_stride))
        if progress is not None:
            progress(k + 1, len(runs), run["run_id"])
    info = [{k: v for k, v in r.items() if k != "path"} for r in runs]
    return concat_scenesets(sets), info


def describe(scenes: SceneSet) -> dict:
    fam = scenes.target_family()
    regular = scenes.regular
    return {
        "scenes": scenes.n_scenes,
        "targets": int(regular.sum()),
        "event_targets": int(scenes.event.sum()),
        "targets_by_family": {
            name: int(((fam == i) & regular).sum()) for i, name in enumerate(FAMILY_NAMES)
        },
    }


def dumps(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=True)
