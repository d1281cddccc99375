"""The forecast at one moment of a stored run, recomputed from its agents table.

``risknet riskmap`` draws it (paper Fig. 11). Nothing needs ``--store-forecasts``:
the recent frames on the 0.2 s grid come back from ``agents/``, the step's
interacting pairs from ``pairs/``, the engine parameters from the run's row in
``runs.parquet``; the forecast and its risk are then made as in the run
(:class:`bridge.sim.forecast.Forecaster`, ``risknet.probabilistic``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as ds

from bridge.sim.forecast import Forecaster, on_grid
from bridge.store.layout import RUNS_FILE, partition_dir
from bridge.store.runs import RunsFileError, readable_runs
from risknet.frame import KIND_LABELS, Frame, PairIndex
from risknet.predict.dataset import DT, MAX_HISTORY


class RiskMapError(ValueError):
    """A dataset, run, time or ego that cannot give a risk map; one line."""


@dataclass(frozen=True, eq=False)
class Moment:
    """A run's forecast at one time: the frame, its pairs and the forecast risk."""

    run_id: str
    scenario: str
    frame: Frame
    pairs: PairIndex
    forecast: object  # risknet.probabilistic.ModeForecast
    risk: dict  # forecast_risk(...): risk_forecast [P], agent_risk_forecast [N], ...
    engine: object  # EngineConfig of the run
    model: str = "learned"  # the forecast model used here

    def ego_row(self, ego_id: str | None) -> int:
        """The row of ``ego_id``, or of the agent with the highest R_i when None."""
        if ego_id is None:
            totals = np.nan_to_num(self.risk["agent_risk_forecast"], nan=-np.inf)
            return int(np.argmax(totals))
        rows = np.flatnonzero(self.frame.agent_id == ego_id)
        if rows.size == 0:
            raise RiskMapError(f"--ego {ego_id!r}: no such agent at t = {self.frame.time:g} s")
        return int(rows[0])


def _run_row(root: Path, run_id: str) -> dict:
    if not (root / RUNS_FILE).is_file():
        raise RiskMapError(f"{root}: not a risknet dataset (no {RUNS_FILE})")
    try:
        rows = readable_runs(root).filter(pc.field("run_id") == run_id).to_pylist()
    except RunsFileError as exc:
        raise RiskMapError(str(exc)) from None
    if not rows:
        raise RiskMapError(f"{root}: no run {run_id!r} in {RUNS_FILE}")
    return rows[0]


def _frames(table) -> list[Frame]:
    """One Frame per step of an agents table (sorted by time)."""
    kinds = {label: k for k, label in enumerate(KIND_LABELS)}
    frames = []
    for time_s in sorted(set(table.column("time").to_pylist())):
        rows = table.filter(pc.field("time") == time_s).to_pydict()
        frames.append(
            Frame.from_kinematics(
                step=rows["step"][0],
                time=time_s,
                agent_id=rows["agent_id"],
                kind=[kinds[k] for k in rows["kind"]],
                x=rows["x"],
                y=rows["y"],
                heading=rows["heading"],
                speed=rows["speed"],
                length=rows["length"],
                width=rows["width"],
                accel=rows["accel"],
                mass=rows["mass"],
                lane=[lane or "" for lane in rows["lane"]],
                lane_pos=rows["lane_pos"],
                speed_limit=rows["speed_limit"],
                vx=rows["vx"],
                vy=rows["vy"],
                leader_id=[leader or "" for leader in rows["leader_id"]],
                leader_gap=rows["leader_gap"],
            )  # fmt: skip
        )
    return frames


def moment(root, run_id: str, time_s: float, model: str | None = None, checkpoint=None) -> Moment:
    """Recompute the forecast of ``run_id`` at ``time_s`` (a multiple of 0.2 s) with
    ``model``; None: the run's own model (``runs.parquet``'s ``forecast``), else learned."""
    from risknet.config import ConfigError, config_from_dict
    from risknet.probabilistic import forecast_risk

    root = Path(root)
    row = _run_row(root, run_id)
    if not (math.isfinite(time_s) and time_s >= 0):
        raise RiskMapError(f"--time {time_s:g}: expected a simulated time of 0 s or more")
    if not on_grid(time_s):
        raise RiskMapError(f"--time {time_s:g}: forecasts are made every {DT:g} s")
    scenario = row["scenario"]
    if model is None:  # "cv", "ca", "learned" or "learned:<checkpoint hash>"
        model = (row.get("forecast") or "learned").split(":", 1)[0]
    try:
        engine = config_from_dict(json.loads(row["engine_config"] or "{}"), source=RUNS_FILE)
    except ConfigError as exc:
        raise RiskMapError(str(exc)) from None
    t0 = time_s - (MAX_HISTORY - 1) * DT - 1e-6
    window = (pc.field("time") >= t0) & (pc.field("time") <= time_s + 1e-6)
    folder = partition_dir(root, "agents", scenario, run_id)
    if not folder.is_dir():  # a row without its data (removed, or another dataset's)
        raise RiskMapError(f"{folder}: missing (the run's agents table)")
    agents = ds.dataset(folder, format="parquet")
    table = agents.to_table(filter=window)
    frames = [f for f in _frames(table) if on_grid(f.time)]
    if not frames or abs(frames[-1].time - time_s) > 1e-6:
        raise RiskMapError(f"--time {time_s:g}: run {run_id} has no step at that time")
    frame = frames[-1]
    pairs_folder = partition_dir(root, "pairs", scenario, run_id)
    if not pairs_folder.is_dir():
        raise RiskMapError(f"{pairs_folder}: missing (the run's pairs table)")
    pairs_ds = ds.dataset(pairs_folder, format="parquet")
    at = (pc.field("time") >= time_s - 1e-6) & (pc.field("time") <= time_s + 1e-6)
    stored = pairs_ds.to_table(columns=["ego_id", "other_id"], filter=at).to_pydict()
    index = {str(a): k for k, a in enumerate(frame.agent_id)}
    pairs = PairIndex(
        np.array([index[str(a)] for a in stored["ego_id"]], dtype=np.int32),
        np.array([index[str(a)] for a in stored["other_id"]], dtype=np.int32),
    )
    forecast = Forecaster(model, scenario, checkpoint)(frames)
    risk = forecast_risk(frame, pairs, forecast, engine.field, engine.forecast)
    return Moment(run_id, scenario, frame, pairs, forecast, risk, engine, model)
