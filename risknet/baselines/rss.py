"""RSS (Responsibility-Sensitive Safety) safe distances, with ad-rss-lib's formulas and defaults.

Geometry: the ego's heading is the longitudinal axis and its normal the
lateral one (the Frame has no lane geometry); the other agent's velocity is
projected onto them and the ego has no lateral velocity of its own in that
frame. Each agent brings its own response time and accelerations: the
vehicle profile of ad-rss-lib, or the pedestrian profile for pedestrians.

Longitudinal (``rss_lon`` [m]):

- same direction (the other's velocity has a non-negative component along
  the ego's heading): rear r, front f by position along the axis,
  ``d = max(0, v_r rho + a_acc rho^2 / 2 + (v_r + rho a_acc)^2 / (2 b_min) - v_f^2 / (2 b_max))``
  with rho, a_acc, b_min of the rear agent and b_max of the front one;
- opposite directions, approaching: both may accelerate during their
  response time and then brake, the ego (taken as the one in its correct
  lane) with ``b_min_correct``, the other with ``b_min``:
  ``d = [v_1 rho + a rho^2/2 + (v_1 + rho a)^2/(2 b_min_correct)]``
  ``  + [v_2 rho + a rho^2/2 + (v_2 + rho a)^2/(2 b_min)]``;
- opposite directions moving apart: 0.

Lateral (``rss_lat`` [m]): each agent may move toward the other at
``a_lat_acc`` during its response time and then brakes laterally at
``a_lat_brake_min``; ``d = mu + max(0, sum of both lateral displacements
toward each other)``, where a displacement counts the braking distance with
the sign of the velocity after the response time.

Margins: ``rss_lon_margin`` = longitudinal gap - rss_lon and
``rss_lat_margin`` = lateral gap - rss_lat [m], where the gaps are the
distances between the boxes along each axis (centre offset minus half the
sizes); negative means the situation violates that RSS distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from risknet.frame import AgentKind, Frame, PairIndex
from risknet.measure_types import Column, Measure


@dataclass(frozen=True)
class RSSParams:
    """ad-rss-lib's default dynamics for vehicles and CARLA's pedestrian profile."""

    response_time_s: float = 1.0
    """[s] rho of the ego (ad-rss-lib: 1 s for the ego vehicle)."""
    response_time_other_s: float = 2.0
    """[s] rho of other vehicles (ad-rss-lib: 2 s)."""
    accel_max: float = 3.5
    """[m/s^2] longitudinal acceleration during the response time."""
    brake_min: float = 4.0
    """[m/s^2] minimum braking the rear vehicle is sure to apply."""
    brake_max: float = 8.0
    """[m/s^2] maximum braking the front vehicle may apply."""
    brake_min_correct: float = 3.0
    """[m/s^2] minimum braking of a vehicle in its correct lane (opposite direction)."""
    lat_accel_max: float = 0.2
    """[m/s^2] lateral acceleration during the response time."""
    lat_brake_min: float = 0.8
    """[m/s^2] minimum lateral braking."""
    lat_fluctuation_margin: float = 0.1
    """[m] mu, the lateral fluctuation margin."""
    ped_response_time_s: float = 0.5
    """[s] pedestrian response time."""
    ped_accel_max: float = 2.0
    """[m/s^2] pedestrian acceleration."""
    ped_brake_min: float = 2.0
    """[m/s^2] pedestrian minimum braking."""
    ped_brake_max: float = 4.0
    """[m/s^2] pedestrian maximum braking."""

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        for name in ("brake_min", "brake_max", "brake_min_correct", "lat_brake_min",
                     "ped_brake_min", "ped_brake_max"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0")


def _profile(frame: Frame, idx: np.ndarray, p: RSSParams, rho_vehicle: float):
    """Per-agent (rho, a_acc, b_min, b_max) arrays: vehicle or pedestrian profile."""
    ped = frame.kind[idx] == AgentKind.PEDESTRIAN
    rho = np.where(ped, p.ped_response_time_s, rho_vehicle)
    a_acc = np.where(ped, p.ped_accel_max, p.accel_max)
    b_min = np.where(ped, p.ped_brake_min, p.brake_min)
    b_max = np.where(ped, p.ped_brake_max, p.brake_max)
    return rho, a_acc, b_min, b_max


def _stopping(v, rho, a_acc, brake):
    """Distance covered accelerating for rho, then braking to a stop."""
    v_resp = v + rho * a_acc
    return v * rho + 0.5 * a_acc * rho**2 + v_resp**2 / (2.0 * brake)


def _lateral_displacement(u, rho, a_acc, brake):
    """Worst-case lateral displacement toward the other; u = velocity toward it."""
    u_resp = u + rho * a_acc
    return u * rho + 0.5 * a_acc * rho**2 + np.sign(u_resp) * u_resp**2 / (2.0 * brake)


def rss_measures(frame: Frame, pairs: PairIndex, config) -> dict[str, np.ndarray]:
    p: RSSParams = config.rss
    i, j = pairs.i, pairs.j
    h = frame.heading[i]
    c, s = np.cos(h), np.sin(h)
    dx = frame.x[j] - frame.x[i]
    dy = frame.y[j] - frame.y[i]
    lon = c * dx + s * dy  # other's position along the ego's heading
    lat = -s * dx + c * dy
    v_i = frame.speed[i]
    v_j_lon = c * frame.vx[j] + s * frame.vy[j]
    v_j_lat = -s * frame.vx[j] + c * frame.vy[j]

    rho_i, acc_i, bmin_i, bmax_i = _profile(frame, i, p, p.response_time_s)
    rho_j, acc_j, bmin_j, bmax_j = _profile(frame, j, p, p.response_time_other_s)

    # Same direction: rear and front by position along the axis.
    ego_rear = lon >= 0
    v_r = np.where(ego_rear, v_i, np.maximum(v_j_lon, 0.0))
    v_f = np.where(ego_rear, np.maximum(v_j_lon, 0.0), v_i)
    rho_r = np.where(ego_rear, rho_i, rho_j)
    acc_r = np.where(ego_rear, acc_i, acc_j)
    bmin_r = np.where(ego_rear, bmin_i, bmin_j)
    bmax_f = np.where(ego_rear, bmax_j, bmax_i)
    same = np.maximum(0.0, _stopping(v_r, rho_r, acc_r, bmin_r) - v_f**2 / (2.0 * bmax_f))

    # Opposite directions: only while approaching (the other ahead, coming toward the ego).
    bmin_correct_i = np.where(frame.kind[i] == AgentKind.PEDESTRIAN, bmin_i, p.brake_min_correct)
    opposite = _stopping(v_i, rho_i, acc_i, bmin_correct_i) + _stopping(
        np.abs(v_j_lon), rho_j, acc_j, bmin_j
    )
    approaching = lon > 0
    rss_lon = np.where(v_j_lon >= 0, same, np.where(approaching, opposite, 0.0))

    # Lateral: velocities toward each other (ego has none in its own frame).
    toward = np.sign(lat)  # +1: other on the ego's left
    u_j = -toward * v_j_lat
    ped_i = frame.kind[i] == AgentKind.PEDESTRIAN
    ped_j = frame.kind[j] == AgentKind.PEDESTRIAN
    lat_acc_i = np.where(ped_i, p.ped_accel_max, p.lat_accel_max)
    lat_acc_j = np.where(ped_j, p.ped_accel_max, p.lat_accel_max)
    lat_brake_i = np.where(ped_i, p.ped_brake_min, p.lat_brake_min)
    lat_brake_j = np.where(ped_j, p.ped_brake_min, p.lat_brake_min)
    disp = _lateral_displacement(np.zeros_like(u_j), rho_i, lat_acc_i, lat_brake_i)
    disp = disp + _lateral_displacement(u_j, rho_j, lat_acc_j, lat_brake_j)
    rss_lat = p.lat_fluctuation_margin + np.maximum(0.0, disp)

    # Box gaps along each axis: half extents of the other's box projected on the ego's axes.
    dh = frame.heading[j] - h
    half_lon_j = 0.5 * (np.abs(np.cos(dh)) * frame.length[j] + np.abs(np.sin(dh)) * frame.width[j])
    half_lat_j = 0.5 * (np.abs(np.sin(dh)) * frame.length[j] + np.abs(np.cos(dh)) * frame.width[j])
    lon_gap = np.abs(lon) - 0.5 * frame.length[i] - half_lon_j
    lat_gap = np.abs(lat) - 0.5 * frame.width[i] - half_lat_j
    return {
        "rss_lon": rss_lon,
        "rss_lat": rss_lat,
        "rss_lon_margin": lon_gap - rss_lon,
        "rss_lat_margin": lat_gap - rss_lat,
    }


def rss_fast(frame: Frame, pairs: PairIndex, config) -> dict[str, np.ndarray]:
    from risknet import fast  # numba compiles or loads its cache on first use

    return fast.rss_columns(frame, pairs, config.rss)


MEASURE = Measure(
    name="rss",
    columns=(
        Column("rss_lon", "m", None, "RSS safe longitudinal distance"),
        Column("rss_lat", "m", None, "RSS safe lateral distance"),
        Column("rss_lon_margin", "m", False, "longitudinal gap minus rss_lon (< 0: unsafe)"),
        Column("rss_lat_margin", "m", False, "lateral gap minus rss_lat (< 0: unsafe)"),
    ),
    compute=rss_measures,
    fast=rss_fast,
)
