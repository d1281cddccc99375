"""Compiled per-pair kernels (numba): the engine's fast path.

Each kernel is a single loop over pairs that fuses what the numpy reference
implementation (``field.py``, ``baselines/*.py``) does with a dozen array
temporaries and gathers: it reads the agent arrays (small, cache resident)
by index and writes one float32 value per pair and column. Arithmetic is in
float64; only the stored results are float32. The reference implementations
stay the definition: ``tests/test_fast.py`` checks that both agree within
float32 tolerance on random frames, and ``risknet bench`` measures the gain.

Why numba: plain numpy is bound by its array temporaries and gathers and falls
well short of the engine's pairs-per-second targets; the fused kernels meet
them (see docs/performance.md) with one small, widely packaged dependency and
no C toolchain at install time. The exported kernels (those with a signature)
are compiled ahead of time into a cached extension module on first use, so a
run loads neither numba nor LLVM; the others, and every kernel where that
module cannot be built, by numba's JIT (``risknet.compiled``).
"""

from __future__ import annotations

import math

import numpy as np

from risknet.compiled import KernelSet
from risknet.frame import AgentKind

KERNELS = KernelSet(__name__)
# The exported kernels' argument types (numba's notation, arrays of any layout): pair
# indices, per-agent float64 inputs, int64 arrays, float32 outputs, scalars.
_P, _A, _L, _O, _F = "int32[:]", "float64[:]", "int64[:]", "float32[:]", "float64"


def _sig(*args: str, returns: str = "void") -> str:
    return f"{returns}({', '.join(args)})"


_NAN = math.nan
_INF = math.inf
# Contraction and reassociation only: results move by an ulp or so, while NaN
# and inf keep their meaning (no "nnan"/"ninf", which would break TTC = inf).
_FASTMATH = {"contract", "reassoc", "arcp", "afn"}


@KERNELS.kernel(
    _sig(_P, _P, *[_A] * 9, _L, _F, _F, "boolean", _F, _F, *[_O] * 5), fastmath=_FASTMATH
)
def field_kernel(
    i, j, x, y, vx, vy, cos_h, sin_h, speed, mass, other_gain, lane_code,
    wave_speed, beta, bearing, lane_factor, min_distance,
    out_field, out_energy, out_alpha_lon, out_alpha_lat, out_distance,
):  # fmt: skip
    # cos/sin of theta come from dot and cross products with the ego's heading
    # vector (precomputed per agent): no trigonometry per pair. ``other_gain`` is
    # k_j times the speeding factor of C_j, per agent: it depends on the other
    # agent alone, and computing it per pair cost a data-dependent branch.
    for p in range(i.shape[0]):
        a = i[p]
        b = j[p]
        dx = x[b] - x[a]
        dy = y[b] - y[a]
        r = math.sqrt(dx * dx + dy * dy)
        mu = mass[a] * mass[b] / (mass[a] + mass[b])
        dvx = vx[a] - vx[b]
        dvy = vy[a] - vy[b]
        c = other_gain[b]
        if lane_factor != 1.0:
            la = lane_code[a]
            lb = lane_code[b]
            if la >= 0 and lb >= 0 and la != lb:
                c *= lane_factor
        energy = 0.5 * c * mu * (dvx * dvx + dvy * dvy)
        if bearing:
            if r > 0.0:
                inv_r = 1.0 / r
                ct = (dx * cos_h[a] + dy * sin_h[a]) * inv_r
                st = (dy * cos_h[a] - dx * sin_h[a]) * inv_r
            else:  # atan2(0, 0) = 0, so theta = -heading_i, as in the reference
                ct = cos_h[a]
                st = -sin_h[a]
        else:
            ct = cos_h[b] * cos_h[a] + sin_h[b] * sin_h[a]
            st = sin_h[b] * cos_h[a] - cos_h[b] * sin_h[a]
        den = wave_speed - speed[b] * ct
        alpha_lon = 0.0
        if den > 0.0:
            alpha_lon = max(0.0, (wave_speed + speed[a] * ct) / den)
        alpha_lat = math.exp(-beta * st * st)
        out_field[p] = alpha_lon * alpha_lat * energy / max(r, min_distance)
        out_energy[p] = energy
        out_alpha_lon[p] = alpha_lon
        out_alpha_lat[p] = alpha_lat
        out_distance[p] = r


@KERNELS.kernel(_sig(_P, _P, _L, _A, _A, *[_O] * 3), fastmath=_FASTMATH)
def lane_kernel(i, j, leader, gap, speed, out_ttc, out_thw, out_drac):
    for p in range(i.shape[0]):
        a = i[p]
        b = j[p]
        if leader[a] == b:
            f, lead = a, b
        elif leader[b] == a:
            f, lead = b, a
        else:
            out_ttc[p] = _NAN
            out_thw[p] = _NAN
            out_drac[p] = _NAN
            continue
        g = max(gap[f], 0.0)
        v_f = speed[f]
        closing = v_f - speed[lead]
        if math.isnan(g):  # a leader without a known gap (a client's frame): no measure
            out_ttc[p] = _NAN
            out_thw[p] = _NAN
            out_drac[p] = _NAN
            continue
        if closing > 0.0:
            out_ttc[p] = g / closing
            out_drac[p] = closing * closing / (2.0 * g) if g > 0.0 else _INF
        else:
            out_ttc[p] = _INF
            out_drac[p] = 0.0
        out_thw[p] = g / v_f if v_f > 0.0 else _INF


@KERNELS.kernel(inline="always", fastmath=_FASTMATH)
def _corners(cx, cy, c, s, length, width, out):
    hl = 0.5 * length
    hw = 0.5 * width
    # front-left, front-right, rear-right, rear-left (as in baselines.ttc2d)
    signs_l = (1.0, 1.0, -1.0, -1.0)
    signs_w = (1.0, -1.0, -1.0, 1.0)
    for k in range(4):
        u = hl * signs_l[k]
        v = hw * signs_w[k]
        out[k, 0] = cx + c * u - s * v
        out[k, 1] = cy + s * u + c * v


@KERNELS.kernel(inline="always", fastmath=_FASTMATH)
def _first_hit(corners, wx, wy, box):
    best = _INF
    for k in range(4):
        sx = box[k, 0]
        sy = box[k, 1]
        ex = box[(k + 1) % 4, 0] - sx
        ey = box[(k + 1) % 4, 1] - sy
        denom = wx * ey - wy * ex
        if abs(denom) < 1e-12:
            continue
        for m in range(4):
            dx = sx - corners[m, 0]
            dy = sy - corners[m, 1]
            t = (dx * ey - dy * ex) / denom
            s = (dx * wy - dy * wx) / denom
            if t >= 0.0 and s >= 0.0 and s <= 1.0 and t < best:
                best = t
    return best


@KERNELS.kernel(inline="always", fastmath=_FASTMATH)
def _overlap(a, b):
    for box_index in range(2):
        box = a if box_index == 0 else b
        for k in range(2):
            nx = -(box[k + 1, 1] - box[k, 1])
            ny = box[k + 1, 0] - box[k, 0]
            amin = _INF
            amax = -_INF
            bmin = _INF
            bmax = -_INF
            for m in range(4):
                pa = a[m, 0] * nx + a[m, 1] * ny
                pb = b[m, 0] * nx + b[m, 1] * ny
                amin = min(amin, pa)
                amax = max(amax, pa)
                bmin = min(bmin, pb)
                bmax = max(bmax, pb)
            if amax < bmin or bmax < amin:
                return False
    return True


@KERNELS.kernel(_sig(_P, _P, *[_A] * 9, _O), fastmath=_FASTMATH)
def ttc2d_kernel(i, j, x, y, vx, vy, cos_h, sin_h, length, width, half_diag, out):
    box_a = np.empty((4, 2))
    box_b = np.empty((4, 2))
    for p in range(i.shape[0]):
        a = i[p]
        b = j[p]
        reach = half_diag[a] + half_diag[b]
        dx = x[b] - x[a]
        dy = y[b] - y[a]
        wx = vx[a] - vx[b]
        wy = vy[a] - vy[b]
        w2 = wx * wx + wy * wy
        t_closest = max(0.0, (dx * wx + dy * wy) / (w2 if w2 > 0.0 else 1.0))
        mx = dx - wx * t_closest
        my = dy - wy * t_closest
        if mx * mx + my * my > reach * reach:
            out[p] = _INF
            continue
        _corners(x[a], y[a], cos_h[a], sin_h[a], length[a], width[a], box_a)
        _corners(x[b], y[b], cos_h[b], sin_h[b], length[b], width[b], box_b)
        if _overlap(box_a, box_b):
            out[p] = 0.0
            continue
        out[p] = min(_first_hit(box_a, wx, wy, box_b), _first_hit(box_b, -wx, -wy, box_a))


@KERNELS.kernel(_sig(_P, _P, *[_A] * 18, _F, *[_O] * 4), fastmath=_FASTMATH)
def rss_kernel(
    i, j, x, y, vx, vy, cos_h, sin_h, speed, length, width,
    rho_ego, rho_other, acc, inv_2bmin, inv_2bmax, inv_2bmin_correct, lat_acc, inv_2lat_b,
    ego_lat_disp, mu, out_lon, out_lat, out_lon_margin, out_lat_margin,
):  # fmt: skip
    # Per-agent profile arrays (vehicle or pedestrian values, 1/(2b) precomputed)
    # replace branches and divisions per pair. The cases of the longitudinal
    # distance (same or opposite direction, who is in front) share their stopping
    # distances and are chosen by selects, not branches: on mixed traffic the
    # branches are unpredictable and cost more than the arithmetic.
    for p in range(i.shape[0]):
        a = i[p]
        b = j[p]
        c = cos_h[a]
        s = sin_h[a]
        dx = x[b] - x[a]
        dy = y[b] - y[a]
        lon = c * dx + s * dy
        lat = -s * dx + c * dy
        v_i = speed[a]
        v_j_lon = c * vx[b] + s * vy[b]
        v_j_lat = -s * vx[b] + c * vy[b]
        # the ego accelerating for rho_ego, then braking (gently or firmly)
        rho_i, acc_i = rho_ego[a], acc[a]
        v_resp_i = v_i + rho_i * acc_i
        base_i = v_i * rho_i + 0.5 * acc_i * rho_i * rho_i
        ego_gentle = base_i + v_resp_i * v_resp_i * inv_2bmin[a]
        ego_correct = base_i + v_resp_i * v_resp_i * inv_2bmin_correct[a]
        # the other, at its speed along the ego's axis, braking gently
        u = abs(v_j_lon)
        rho_j, acc_j = rho_other[b], acc[b]
        v_resp_j = u + rho_j * acc_j
        other_gentle = u * rho_j + 0.5 * acc_j * rho_j * rho_j + v_resp_j * v_resp_j * inv_2bmin[b]
        ego_behind = ego_gentle - v_j_lon * v_j_lon * inv_2bmax[b]
        ego_ahead = other_gentle - v_i * v_i * inv_2bmax[a]
        same = max(0.0, ego_behind if lon >= 0.0 else ego_ahead)
        opposite = ego_correct + other_gentle if lon > 0.0 else 0.0
        rss_lon = same if v_j_lon >= 0.0 else opposite
        # lateral: the other's speed toward the ego (0 when level with it)
        u_j = -v_j_lat if lat > 0.0 else v_j_lat
        u_j = u_j if lat != 0.0 else 0.0
        rho_l, acc_l = rho_other[b], lat_acc[b]
        u_resp = u_j + rho_l * acc_l
        disp = u_j * rho_l + 0.5 * acc_l * rho_l * rho_l + abs(u_resp) * u_resp * inv_2lat_b[b]
        rss_lat = mu + max(0.0, ego_lat_disp[a] + disp)
        cdh = abs(cos_h[b] * c + sin_h[b] * s)  # |cos| and |sin| of heading_j - heading_i
        sdh = abs(sin_h[b] * c - cos_h[b] * s)
        half_lon_j = 0.5 * (cdh * length[b] + sdh * width[b])
        half_lat_j = 0.5 * (sdh * length[b] + cdh * width[b])
        out_lon[p] = rss_lon
        out_lat[p] = rss_lat
        out_lon_margin[p] = abs(lon) - 0.5 * length[a] - half_lon_j - rss_lon
        out_lat_margin[p] = abs(lat) - 0.5 * width[a] - half_lat_j - rss_lat


@KERNELS.kernel(_sig(_P, _P, *[_A] * 8, _L, _A, *[_F] * 5, _O), fastmath=_FASTMATH)
def drf_kernel(
    i, j, x, y, cos_h, sin_h, speed, length, width, half_diag, kind, cost_table, p_par, t_la,
    c_m, m_slope, min_la, out,
):  # fmt: skip
    grid = (-1.0 / 3.0, 0.0, 1.0 / 3.0)
    for p in range(i.shape[0]):
        a = i[p]
        b = j[p]
        c = cos_h[a]
        s = sin_h[a]
        d_la = max(t_la * speed[a], min_la)
        # Quick reject: the other's box lies wholly behind the ego, past the
        # look-ahead, or so far to the side that exp(-y^2 / 2 sigma^2) < 1e-14
        # everywhere on it (0 in float32, far below any stored value).
        dx0 = x[b] - x[a]
        dy0 = y[b] - y[a]
        along0 = c * dx0 + s * dy0
        across0 = -s * dx0 + c * dy0
        reach = half_diag[b]
        sigma_max = m_slope * d_la + c_m
        if along0 < -reach or along0 > d_la + reach or abs(across0) > reach + 8.0 * sigma_max:
            out[p] = 0.0
            continue
        cj = cos_h[b]
        sj = sin_h[b]
        total = 0.0
        for gu in grid:
            u = length[b] * gu
            for gv in grid:
                v = width[b] * gv
                dx = x[b] + cj * u - sj * v - x[a]
                dy = y[b] + sj * u + cj * v - y[a]
                along = c * dx + s * dy
                if along < 0.0 or along > d_la:
                    continue
                across = -s * dx + c * dy
                sigma = m_slope * along + c_m
                q = (across * across) / (2.0 * sigma * sigma)
                if q > 32.0:  # exp(-32) ~ 1e-14 of the height: below anything worth storing
                    continue
                height = p_par * (along - d_la) ** 2
                total += height * math.exp(-q)
        out[p] = cost_table[kind[b]] * length[b] * width[b] * total / 9.0


@KERNELS.kernel(fastmath=_FASTMATH)
def forecast_kernel(
    i, j, coef, ego_x, ego_y, ego_vx, ego_vy, ego_speed, ego_hx, ego_hy, ego_prob,
    x, y, vx, vy, speed, hx, hy, prob, wave_speed, beta, bearing, min_distance,
    out, out_closing,
):  # fmt: skip
    # The forecast field of ``risknet.probabilistic`` (eq. 26-30), fused per pair:
    # ego arrays [N, K, H] (K ego modes), the others' [N, L, H], probabilities
    # [N, K] and [N, L]; adds pi_j^l sum_k pi_i^k F^{kl}(h) into ``out`` [P, L, H],
    # for the paper's energy and the closing-energy variant (the numpy reference,
    # ``probabilistic._mode_terms``, is the definition); an ``out`` of [P, 1, H]
    # gets the sum over l instead. The caller zeroes ``out``. A missing forecast has
    # NaN probabilities and positions, which carry through to NaN. The step loop is
    # innermost: it runs over contiguous memory and writes each value once.
    n_ego, n_modes, n_steps = ego_x.shape[1], x.shape[1], x.shape[2]
    per_mode = out.shape[1] > 1
    for p in range(i.shape[0]):
        a = i[p]
        b = j[p]
        for m in range(n_modes):
            slot = m if per_mode else 0
            for k in range(n_ego):
                weight = ego_prob[a, k] * prob[b, m] * coef[p]
                for h in range(n_steps):
                    dx = x[b, m, h] - ego_x[a, k, h]
                    dy = y[b, m, h] - ego_y[a, k, h]
                    r = math.sqrt(dx * dx + dy * dy)
                    rx, ry = 1.0, 0.0  # atan2(0, 0) = 0 where they coincide
                    if r > 0.0:
                        inv_r = 1.0 / r
                        rx, ry = dx * inv_r, dy * inv_r
                    dvx = ego_vx[a, k, h] - vx[b, m, h]
                    dvy = ego_vy[a, k, h] - vy[b, m, h]
                    relative = dvx * dvx + dvy * dvy
                    c = max(dvx * rx + dvy * ry, 0.0)
                    c = c * c if r >= min_distance else relative
                    if bearing:
                        ux, uy = rx, ry
                    else:
                        ux, uy = hx[b, m, h], hy[b, m, h]
                    hxi, hyi = ego_hx[a, k, h], ego_hy[a, k, h]
                    ct = ux * hxi + uy * hyi
                    st = uy * hxi - ux * hyi
                    den = wave_speed - speed[b, m, h] * ct
                    w = 0.0
                    if den > 0.0:
                        w = max((wave_speed + ego_speed[a, k, h] * ct) / den, 0.0)
                    w *= math.exp(-beta * st * st) * weight / max(r, min_distance)
                    out[p, slot, h] += relative * w
                    out_closing[p, slot, h] += c * w


# -- glue: Frame + pairs + parameters -> columns ---------------------------------


def _out(n: int, count: int) -> list[np.ndarray]:
    return [np.empty(n, dtype=np.float32) for _ in range(count)]


def _idx(pairs):
    return pairs.i, pairs.j  # int32: half the memory traffic of int64 indices


def _per_agent(frame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """cos and sin of the heading, half the box diagonal and the kind as int64, per
    agent: what several kernels take, computed once per frame and kept on it (a
    Frame's arrays are not changed once it is built). On a small scene the numpy
    calls around the kernels, not the kernels, are most of a step's scoring."""
    derived = frame.__dict__.get("_fast_per_agent")
    if derived is None:
        derived = (
            np.cos(frame.heading),
            np.sin(frame.heading),
            0.5 * np.hypot(frame.length, frame.width),
            frame.kind.astype(np.int64),
        )
        frame.__dict__["_fast_per_agent"] = derived  # frozen dataclass: not via setattr
    return derived


_TABLES: dict[tuple[str, int], tuple[object, np.ndarray]] = {}


def _by_kind(name: str, params, build) -> np.ndarray:
    """``build(params)`` (a table indexed by AgentKind), kept while ``params`` is the
    same object: parameter sets live as long as a run or a service."""
    key = (name, id(params))
    hit = _TABLES.get(key)
    if hit is None or hit[0] is not params:
        if len(_TABLES) > 64:  # a process that makes many parameter sets
            _TABLES.clear()
        hit = _TABLES[key] = (params, build(params))
    return hit[1]


def field_columns(frame, pairs, params) -> dict[str, np.ndarray]:
    i, j = _idx(pairs)
    cos_h, sin_h, _, kind = _per_agent(frame)
    if params.lane_boundary_factor != 1.0:
        lanes = frame.lane.astype(str)
        _, lane_code = np.unique(lanes, return_inverse=True)
        lane_code = np.where(lanes == "", -1, lane_code).astype(np.int64)
    else:
        lane_code = np.zeros(frame.n, dtype=np.int64)
    limit = frame.speed_limit
    with np.errstate(divide="ignore", invalid="ignore"):
        speeding = (limit > 0.0) & (frame.speed > limit)  # NaN limit: no speeding factor
        factor = np.where(speeding, 1.0 + params.speeding_gain * (frame.speed / limit - 1.0), 1.0)
    other_gain = _by_kind("k", params, type(params).k_table)[kind] * factor
    out = _out(pairs.size, 5)
    field_kernel(
        i, j, frame.x, frame.y, frame.vx, frame.vy, cos_h, sin_h,
        frame.speed, frame.mass, other_gain, lane_code,
        params.wave_speed_mps, params.beta, params.angle == "bearing",
        params.lane_boundary_factor, params.min_distance_m, *out,
    )  # fmt: skip
    names = ("field", "energy", "alpha_lon", "alpha_lat", "distance")
    return dict(zip(names, out, strict=True))


def lane_columns(frame, pairs, lead) -> dict[str, np.ndarray]:
    i, j = _idx(pairs)
    out = _out(pairs.size, 3)
    lane_kernel(i, j, lead.index, lead.gap, frame.speed, *out)
    return dict(zip(("ttc", "thw", "drac"), out, strict=True))


def ttc2d_columns(frame, pairs) -> dict[str, np.ndarray]:
    i, j = _idx(pairs)
    cos_h, sin_h, half_diag, _ = _per_agent(frame)
    (out,) = _out(pairs.size, 1)
    ttc2d_kernel(i, j, frame.x, frame.y, frame.vx, frame.vy, cos_h, sin_h, frame.length,
                 frame.width, half_diag, out)  # fmt: skip
    return {"ttc_2d": out}


def _rss_tables(p) -> np.ndarray:
    """The per-agent inputs of ``rss_kernel`` by AgentKind (pedestrian or vehicle
    values; 1/(2b) precomputed), one row per input."""
    ped = np.array([k == AgentKind.PEDESTRIAN for k in AgentKind])

    def pick(ped_value, vehicle_value):
        return np.where(ped, ped_value, vehicle_value).astype(np.float64)

    rho_ego = pick(p.ped_response_time_s, p.response_time_s)
    lat_acc = pick(p.ped_accel_max, p.lat_accel_max)
    inv_2lat_b = 0.5 / pick(p.ped_brake_min, p.lat_brake_min)
    # the ego's own lateral move toward the other, from rest: a per-agent constant
    resp = rho_ego * lat_acc
    ego_lat_disp = 0.5 * lat_acc * rho_ego * rho_ego + np.abs(resp) * resp * inv_2lat_b
    return np.stack([
        rho_ego,
        pick(p.ped_response_time_s, p.response_time_other_s),
        pick(p.ped_accel_max, p.accel_max),
        0.5 / pick(p.ped_brake_min, p.brake_min),
        0.5 / pick(p.ped_brake_max, p.brake_max),
        0.5 / pick(p.ped_brake_min, p.brake_min_correct),
        lat_acc,
        inv_2lat_b,
        ego_lat_disp,
    ])  # fmt: skip


def rss_columns(frame, pairs, p) -> dict[str, np.ndarray]:
    i, j = _idx(pairs)
    cos_h, sin_h, _, kind = _per_agent(frame)
    # one gather for every per-agent input: rows of a C-ordered array are contiguous
    (rho_ego, rho_other, acc, inv_2bmin, inv_2bmax, inv_2bmin_correct, lat_acc, inv_2lat_b,
     ego_lat_disp) = _by_kind("rss", p, _rss_tables)[:, kind]  # fmt: skip
    out = _out(pairs.size, 4)
    rss_kernel(
        i, j, frame.x, frame.y, frame.vx, frame.vy, cos_h, sin_h,
        frame.speed, frame.length, frame.width, rho_ego, rho_other, acc,
        inv_2bmin, inv_2bmax, inv_2bmin_correct,
        lat_acc, inv_2lat_b, ego_lat_disp, p.lat_fluctuation_margin, *out,
    )  # fmt: skip
    names = ("rss_lon", "rss_lat", "rss_lon_margin", "rss_lat_margin")
    return dict(zip(names, out, strict=True))


def _drf_costs(p) -> np.ndarray:
    return np.array([p.cost_by_kind[k.label] for k in AgentKind], dtype=np.float64)


def drf_columns(frame, pairs, p) -> dict[str, np.ndarray]:
    i, j = _idx(pairs)
    cos_h, sin_h, half_diag, kind = _per_agent(frame)
    (out,) = _out(pairs.size, 1)
    drf_kernel(i, j, frame.x, frame.y, cos_h, sin_h, frame.speed, frame.length, frame.width,
               half_diag, kind, _by_kind("drf", p, _drf_costs), p.p, p.t_la_s, p.c_m, p.m,
               p.min_lookahead_m, out)  # fmt: skip
    return {"drf": out}


@KERNELS.kernel(_sig(_P, _O, "float64[:]"))
def ego_totals_kernel(i, values, out):
    """Adds each pair's finite value to its ego's total, ``out[i[p]]``, in pair order
    and in float64 (no fastmath: the sums are numpy's ``bincount``'s, bit for bit).
    A run of pairs of one ego (pairs come sorted by ego) adds in a register."""
    n = i.shape[0]
    p = 0
    while p < n:
        a = i[p]
        total = out[a]
        while p < n and i[p] == a:
            v = values[p]
            if math.isfinite(v):
                total += v
            p += 1
        out[a] = total


# -- neighbours: a uniform grid, pairs emitted already sorted --------------------


@KERNELS.kernel(inline="always")
def _column_span(sorted_keys, ny, gx, gy):
    """The positions, in the agents sorted by cell (``_cells``), of the cells (gx, gy - 1)
    to (gx, gy + 1) that lie in the grid: their keys are consecutive, so the three
    cells are one span, found with two binary searches instead of six."""
    if gx < 0:
        return 0, 0
    lo = gx * ny + max(gy - 1, 0)
    hi = gx * ny + min(gy + 1, ny - 1)
    return (
        np.searchsorted(sorted_keys, lo, side="left"),
        np.searchsorted(sorted_keys, hi, side="right"),
    )


@KERNELS.kernel(inline="always")
def _interacts(dx, dy, r2, cos_a, sin_a, cos_b, sin_b, both_road, use_cut, cos_opposing, cutoff):
    """Whether b, at (dx, dy) from a, is a's neighbour: within the radius (``r2`` its
    square), and not an opposing road vehicle beyond the lateral ``cutoff`` when
    ``use_cut``. Scalars only: with the arrays as arguments the search ran 2-4x
    slower (numba counts references to each array at every call)."""
    if dx * dx + dy * dy > r2:
        return False
    if use_cut and both_road and cos_a * cos_b + sin_a * sin_b < cos_opposing:
        ux = cos_a - cos_b
        uy = sin_a - sin_b
        norm = max(math.sqrt(ux * ux + uy * uy), 1e-12)
        if abs(ux * dy - uy * dx) / norm > cutoff:
            return False
    return True


@KERNELS.kernel()
def _grid_pairs(
    x, y, cos_h, sin_h, is_road, order, cell_of_sorted, cell_x, cell_y, ny, radius, use_cut,
    cos_opposing, cutoff, small_lo, small_hi, xs, ys, cos_s, sin_s, road_s, count_only,
    starts, out_j,
):  # fmt: skip
    """For every agent a, the agents b != a within ``radius`` (minus opposing separated
    road vehicles), in increasing b. An agent whose group is small (``small_lo[a]``
    >= 0) is tested against each agent of its group, ``small_lo[a]:small_hi[a]``,
    in turn; any other looks in the 3 x 3 cells around its own, whose agents' x, y,
    heading and road flag ``xs`` ... ``road_s`` hold in cell order. With ``count_only``
    it only counts them (into ``starts``); otherwise it writes them at ``starts``
    (known from a counting pass) or, when ``starts[n]`` is -1, one agent after the
    other, filling ``starts`` as it goes, and returns -1 as soon as ``out_j`` is too
    small."""
    n = x.shape[0]
    r2 = radius * radius
    buf = np.empty(n, dtype=np.int32)
    total = 0
    sequential = not count_only and starts[n] == -1
    for a in range(n):
        m = 0
        if small_lo[a] >= 0:  # in increasing b already
            for b in range(small_lo[a], small_hi[a]):
                if b != a and _interacts(x[b] - x[a], y[b] - y[a], r2, cos_h[a], sin_h[a],
                                         cos_h[b], sin_h[b], is_road[a] and is_road[b],
                                         use_cut, cos_opposing, cutoff):  # fmt: skip
                    buf[m] = b
                    m += 1
        else:
            for gx in range(cell_x[a] - 1, cell_x[a] + 2):
                lo, hi = _column_span(cell_of_sorted, ny, gx, cell_y[a])
                for k in range(lo, hi):
                    b = order[k]
                    if b != a and _interacts(xs[k] - x[a], ys[k] - y[a], r2, cos_h[a],
                                             sin_h[a], cos_s[k], sin_s[k],
                                             is_road[a] and road_s[k], use_cut,
                                             cos_opposing, cutoff):  # fmt: skip
                        buf[m] = b
                        m += 1
            # insertion sort: a handful to a few hundred neighbours per agent
            for u in range(1, m):
                v = buf[u]
                w = u - 1
                while w >= 0 and buf[w] > v:
                    buf[w + 1] = buf[w]
                    w -= 1
                buf[w + 1] = v
        if count_only:
            starts[a + 1] = starts[a] + m
        else:
            if sequential:
                if total + m > out_j.shape[0]:
                    return -1
                starts[a] = total
            base = starts[a]
            for u in range(m):
                out_j[base + u] = buf[u]
        total += m
    if sequential:
        starts[n] = total
    return total


@KERNELS.kernel()
def _cells(x, y, size, group):
    """Square cells of ``size``: each agent's cell (x, y), the agents sorted by cell,
    their sorted cell keys (x * ny + y) and ny; an agent's neighbours within ``size``
    lie in the 3 x 3 cells around its own. ``group`` (one per agent, or empty: one
    group) keeps groups apart: each group's cells lie beyond every other's
    neighbourhood (several steps scored in one call)."""
    n = x.shape[0]
    x0 = x.min()
    y0 = y.min()
    cell_x = np.empty(n, dtype=np.int64)
    cell_y = np.empty(n, dtype=np.int64)
    for a in range(n):
        cell_x[a] = int(math.floor((x[a] - x0) / size))
        cell_y[a] = int(math.floor((y[a] - y0) / size))
    if group.shape[0] == n:
        stride = cell_x.max() + 3  # two empty columns of cells between groups
        for a in range(n):
            cell_x[a] += group[a] * stride
    ny = cell_y.max() + 1
    keys = cell_x * ny + cell_y
    order = np.argsort(keys, kind="mergesort")  # stable: equal cells keep agent order
    return cell_x, cell_y, order, keys[order], ny


#: A group (a step) of at most this many agents tests every pair of its agents: at
#: the default intersection (~32 agents a step, most of them within each other's
#: radius) that is cheaper than nine cell look-ups and a sort per agent.
SMALL_GROUP = 64


@KERNELS.kernel()
def _small_groups(group, n):
    """Per agent, the rows [lo, hi) of its group if the group holds at most
    ``SMALL_GROUP`` agents, else -1 (``group``: nondecreasing, or empty: one group)."""
    small_lo = np.full(n, -1, dtype=np.int64)
    small_hi = np.full(n, -1, dtype=np.int64)
    lo = 0
    while lo < n:
        hi = lo + 1
        if group.shape[0] == n:
            while hi < n and group[hi] == group[lo]:
                hi += 1
        else:
            hi = n
        if hi - lo <= SMALL_GROUP:
            for a in range(lo, hi):
                small_lo[a] = lo
                small_hi[a] = hi
        lo = hi
    return small_lo, small_hi


@KERNELS.kernel(
    _sig(*[_A] * 4, "boolean[:]", _F, "boolean", _F, _F, _L, returns=f"Tuple(({_P}, {_P}))")
)
def _grid_index(x, y, cos_h, sin_h, is_road, radius, use_cut, cos_opposing, cutoff, group):
    """Cells of ``radius``, agents sorted by cell, then the pairs: (i, j) as int32;
    only pairs within one ``group`` (see ``_cells``)."""
    n = x.shape[0]
    # cells a little wider than the radius, as in nearest_neighbours: rounding in the
    # cell index must never put two agents exactly ``radius`` apart two cells apart
    cell_x, cell_y, order, sorted_keys, ny = _cells(x, y, radius * (1.0 + 1e-6) + 1e-9, group)
    small_lo, small_hi = _small_groups(group, n)
    # the candidates' attributes in cell order: a cell's agents are read one after the
    # other instead of gathered through ``order``
    cand = (x[order], y[order], cos_h[order], sin_h[order], is_road[order])
    args = (x, y, cos_h, sin_h, is_road, order, sorted_keys, cell_x, cell_y, ny, radius,
            use_cut, cos_opposing, cutoff, small_lo, small_hi, *cand)  # fmt: skip
    # One pass into a buffer of 64 neighbours per agent on average (traffic has tens);
    # denser frames overflow it and take the count-then-fill pair of passes.
    starts = np.zeros(n + 1, dtype=np.int64)
    starts[n] = -1
    out_j = np.empty(64 * n, dtype=np.int32)
    total = _grid_pairs(*args, False, starts, out_j)
    if total < 0:
        starts = np.zeros(n + 1, dtype=np.int64)
        _grid_pairs(*args, True, starts, out_j[:0])
        out_j = np.empty(starts[n], dtype=np.int32)
        _grid_pairs(*args, False, starts, out_j)
    else:
        out_j = out_j[:total].copy()
    out_i = np.empty(out_j.shape[0], dtype=np.int32)
    for a in range(n):
        out_i[starts[a] : starts[a + 1]] = a
    return out_i, out_j


@KERNELS.kernel(inline="always")
def _nearer(d, b, d_other, b_other):
    """Whether (distance d, index b) comes before (d_other, b_other): nearer, then lower index."""
    return d < d_other or (d == d_other and b < b_other)


@KERNELS.kernel()
def nearest_neighbours(x, y, cos_h, sin_h, radius, same_direction, out):
    """The predictor's graph (``risknet.predict.dataset.select_neighbours``): writes
    ``out [N, 1 + k]``, each agent itself, then the k nearest others within ``radius``
    (distance <= radius), nearest first, ties by index, -1 where there are fewer;
    with ``same_direction`` only others heading within 90 degrees (cos of the heading
    difference > 0)."""
    n = x.shape[0]
    k = out.shape[1] - 1
    if n == 0:
        return
    # cells a little wider than the radius, so that rounding in the cell index never
    # puts a neighbour two cells away
    cell_x, cell_y, order, sorted_keys, ny = _cells(
        x, y, radius * (1.0 + 1e-6) + 1e-9, np.empty(0, dtype=np.int64)
    )
    best_d = np.empty(max(k, 1))
    best_j = np.empty(max(k, 1), dtype=np.int64)
    for a in range(n):
        m = 0
        for gx in range(cell_x[a] - 1, cell_x[a] + 2):
            lo, hi = _column_span(sorted_keys, ny, gx, cell_y[a])
            for s in range(lo, hi):
                b = order[s]
                if b == a:
                    continue
                dx = x[b] - x[a]
                dy = y[b] - y[a]
                d = math.sqrt(dx * dx + dy * dy)
                if d > radius:
                    continue
                if same_direction and cos_h[a] * cos_h[b] + sin_h[a] * sin_h[b] <= 0.0:
                    continue
                if m == k:  # full: b must come before the last kept
                    if k == 0 or not _nearer(d, b, best_d[k - 1], best_j[k - 1]):
                        continue
                    w = k - 1
                else:
                    w = m
                    m += 1
                while w > 0 and _nearer(d, b, best_d[w - 1], best_j[w - 1]):
                    best_d[w] = best_d[w - 1]
                    best_j[w] = best_j[w - 1]
                    w -= 1
                best_d[w] = d
                best_j[w] = b
        out[a, 0] = a
        for u in range(k):
            out[a, 1 + u] = best_j[u] if u < m else -1


_ONE_GROUP = np.empty(0, dtype=np.int64)
_PEDESTRIAN = int(AgentKind.PEDESTRIAN)  # a plain int: an enum member's lookup costs a call


def grid_pairs(frame, params, group=None):
    """Ordered pairs (i, j) sorted by (i, j); the same set as ``neighbors._reference_pairs``.

    ``group`` (int64 per agent, nondecreasing): pairs only within a group, as for
    several steps' frames concatenated (``risknet.engine.score_frames``)."""
    from risknet.frame import PairIndex

    if frame.n < 2:
        return PairIndex.empty()
    cos_h, sin_h, _, kind = _per_agent(frame)
    use_cut = params.opposing_lateral_cutoff_m is not None
    out_i, out_j = _grid_index(
        frame.x, frame.y, cos_h, sin_h, kind != _PEDESTRIAN,
        float(params.radius_m), use_cut,
        float(np.cos(np.deg2rad(params.opposing_angle_deg))),
        float(params.opposing_lateral_cutoff_m) if use_cut else 0.0,
        _ONE_GROUP if group is None else group,
    )  # fmt: skip
    return PairIndex(out_i, out_j)


KERNELS.bind(globals())
