"""The MTP-GO-style graph GRU predictor (paper section 4.2.2, eq. 14-24).

Encoder (eq. 14-19): a GRU per node whose gate pre-activations come from two
graph layers, one on the inputs (``GNN_f``) and one on the previous hidden
states (``GNN_h``). Each graph layer is a GATv2-style neighbour attention
(``e_ij = a^T LeakyReLU(W_dst x_i + W_src x_j)``, softmax over the present
neighbours and the node itself) whose messages are scaled by a distance edge
weight ``exp(-(d_ij / bandwidth)^2)`` (MTP-GO; d at the current history step).
Inputs are edge features: the sender's state in the receiver's frame (origin
at the receiver's position at t, x along its heading at t), so the model is
invariant to where and in which direction the scene lies.

Decoder (eq. 20-24): per target and mode a GRU cell that, at each of the 25
future steps, attends over the target's encoder states (eq. 20-21), takes the
current motion state, and emits the control input (acceleration, 2) and the
Cholesky factor of the process-noise covariance Q (3) of the double-integrator
motion model; the EKF time update (``ekf.py``, eq. 22-23) propagates the
covariance. The decoder's graph is the one at the prediction time t: it uses
the neighbours' final encoder states only, nothing about the future. Mode
probabilities (eq. 24) come from the target's last encoder state and its
neighbourhood context.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from risknet.predict import ekf
from risknet.predict.config import ModelConfig
from risknet.predict.dataset import (
    HORIZON,
    MAX_HISTORY,
    N_KINDS,
    R_AX,
    R_AY,
    R_HEAD,
    R_LKNOWN,
    R_LOFF,
    R_PRESENT,
    R_VX,
    R_VY,
    R_X,
    R_Y,
)

POS_SCALE = 10.0  # [m]
VEL_SCALE = 10.0  # [m/s]
ACC_SCALE = 3.0  # [m/s^2]
LANE_SCALE = 2.0  # [m]
N_EDGE_FEATURES = 2 + 2 + 2 + 2 + 2 + N_KINDS + 1


def _softmax(x: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dim; written out, it is several times faster than
    ``torch.softmax`` on CPU for the short rows here (11 neighbours, 15 steps)."""
    e = torch.exp(x - x.amax(-1, keepdim=True))
    return e / e.sum(-1, keepdim=True)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` for an index array of any shape (index_select: much faster than ``x[idx]``)."""
    return x.index_select(0, idx.reshape(-1)).reshape(*idx.shape, *x.shape[1:])


def _rotate(x: torch.Tensor, y: torch.Tensor, c: torch.Tensor, s: torch.Tensor):
    """World vector -> frame with heading (c, s) = (cos psi, sin psi)."""
    return c * x + s * y, -s * x + c * y


def edge_features(raw: torch.Tensor, kind: torch.Tensor, nb: torch.Tensor, bandwidth: torch.Tensor):
    """Features of every edge (receiver i, slot k) at every history step.

    raw ``[M, T, C]`` (world frame), kind ``[M]``, nb ``[M, K1]`` (-1 = none).
    Returns feats ``[T, M, K1, F]``, mask ``[T, M, K1]`` (edge valid and sender
    present), weight ``[T, M, K1]`` (distance edge weight; 1 on the self edge):
    time first, so that the encoder's step ``feats[s]`` is one contiguous block.
    """
    m, k1 = nb.shape
    t = raw.shape[1]
    valid = nb >= 0
    j = nb.clamp(min=0)
    # Channel-major [C, T, M, K1] throughout: every channel below is one contiguous
    # block, the mask and weight come out time-major as they are, and the features
    # are written channel by channel and turned into [T, M, K1, F] by one 2-D
    # transpose (several times faster than stacking along the last axis).
    by_channel = raw.permute(2, 1, 0).contiguous()  # [C, T, M]
    sender = by_channel.index_select(2, j.reshape(-1)).view(-1, t, m, k1)  # [C, T, M, K1]
    last = raw[None, :, -1, None]  # [1, M, 1, C]: each receiver's state at t
    c = torch.cos(last[..., R_HEAD])
    s = torch.sin(last[..., R_HEAD])
    dx = sender[R_X] - last[..., R_X]
    dy = sender[R_Y] - last[..., R_Y]
    px, py = _rotate(dx, dy, c, s)
    vx, vy = _rotate(sender[R_VX], sender[R_VY], c, s)
    ax, ay = _rotate(sender[R_AX], sender[R_AY], c, s)
    dpsi = sender[R_HEAD] - last[..., R_HEAD]
    present = sender[R_PRESENT] * valid  # [T, M, K1]
    out = torch.empty(N_EDGE_FEATURES, t, m, k1, dtype=raw.dtype)
    torch.stack(
        [
            px / POS_SCALE,
            py / POS_SCALE,
            vx / VEL_SCALE,
            vy / VEL_SCALE,
            ax / ACC_SCALE,
            ay / ACC_SCALE,
            torch.cos(dpsi),
            torch.sin(dpsi),
            sender[R_LOFF] / LANE_SCALE,
            sender[R_LKNOWN],
        ],
        0,
        out=out[:10],
    )
    onehot = nn.functional.one_hot(_gather(kind, j), N_KINDS).to(raw.dtype)  # [M, K1, K]
    out[10 : 10 + N_KINDS] = onehot.permute(2, 0, 1)[:, None]
    out[10 + N_KINDS] = present
    out *= present  # absent senders zeroed
    feats = out.view(N_EDGE_FEATURES, -1).t().contiguous().view(t, m, k1, N_EDGE_FEATURES)
    # distance between receiver and sender at the same history step
    recv = by_channel[:, :, :, None]  # [C, T, M, 1]
    dist = torch.hypot(sender[R_X] - recv[R_X], sender[R_Y] - recv[R_Y])
    weight = torch.exp(-((dist / bandwidth[None, :, None]) ** 2))
    weight[:, :, 0] = 1.0
    return feats, present > 0.5, weight * present


class GraphAttention(nn.Module):
    """GATv2-style attention over a node's neighbour slots; messages scaled by edge weights.

    ``out_i = W sum_j alpha_ij w_ij x_j``: the message map is linear, so the sum is
    taken before it (the same value as summing mapped messages, at a tenth of the
    cost); the biases are the GRU's b_r, b_z, b_h of eq. (16)-(18).
    """

    def __init__(self, in_features: int, out_features: int, attention: int) -> None:
        super().__init__()
        self.message = nn.Linear(in_features, out_features, bias=False)
        self.src = nn.Linear(in_features, attention, bias=False)
        self.dst = nn.Linear(in_features, attention)
        self.score = nn.Linear(attention, 1, bias=False)

    def forward(self, x_nb, x_self, weight, mask, src_nb=None):
        """x_nb ``[M, K1, Fin]``, x_self ``[M, Fin]``, weight/mask ``[M, K1]`` -> ``[M, Fout]``.

        ``src_nb`` (optional) is ``self.src`` already applied to the senders, gathered.
        """
        src = self.src(x_nb) if src_nb is None else src_nb
        e = self.score(nn.functional.leaky_relu(self.dst(x_self)[:, None] + src, 0.2))
        e = e.squeeze(-1).masked_fill(~mask, -1e9)
        alpha = _softmax(e) * mask * weight
        if x_nb.shape[-1] < 32:  # bmm is slow at narrow odd widths (the 17 input features)
            return self.message((alpha[..., None] * x_nb).sum(1))
        return self.message(torch.bmm(alpha[:, None, :], x_nb).squeeze(1))


class GraphGRUEncoder(nn.Module):
    """Eq. (14)-(19): r, z and candidate pre-activations from GNN_f(inputs) + GNN_h(hidden)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        h = cfg.hidden
        self.hidden = h
        self.gnn_f = GraphAttention(N_EDGE_FEATURES, 3 * h, cfg.attention)
        self.gnn_h = GraphAttention(h, 3 * h, cfg.attention)
        self.bias = nn.Parameter(torch.zeros(3 * h))

    def forward(self, feats, mask, weight, nb):
        t, m, k1, _ = feats.shape
        j = nb.clamp(min=0)
        h = feats.new_zeros(m, self.hidden)
        seen = torch.zeros(m, dtype=torch.bool, device=feats.device)
        states = []
        for step in range(t):
            present_self = mask[step, :, 0]
            kappa = self.gnn_f(feats[step], feats[step, :, 0], weight[step], mask[step])
            kr, kz, kh = kappa.chunk(3, -1)
            br, bz, bh = self.bias.chunk(3)
            if step == 0:  # h = 0 and GNN_h's messages have no bias: they are zero
                z = torch.sigmoid(kz + bz)
                h = torch.where(present_self[:, None], (1 - z) * torch.tanh(kh + bh), h)
                seen = present_self
                states.append(h)
                continue
            # hidden messages: from neighbours seen before this step (and the node itself)
            hmask = _gather(seen, j) & (nb >= 0)
            hmask[:, 0] = True
            xi = self.gnn_h(_gather(h, j), h, weight[step], hmask, _gather(self.gnn_h.src(h), j))
            xr, xz, xh = xi.chunk(3, -1)
            r = torch.sigmoid(kr + xr + br)  # (16)
            z = torch.sigmoid(kz + xz + bz)  # (17)
            cand = torch.tanh(kh + r * xh + bh)  # (18)
            new = (1 - z) * cand + z * h  # (19)
            h = torch.where(present_self[:, None], new, h)
            seen = seen | present_self
            states.append(h)
        return torch.stack(states, 1)  # [M, T, H]


class Predictor(nn.Module):
    """Forward: a batch of scenes -> per target L modes of positions, covariances, logits."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or ModelConfig()
        c = self.cfg
        self.encoder = GraphGRUEncoder(c)
        self.context = GraphAttention(c.hidden, c.hidden, c.attention)
        self.mode_head = nn.Sequential(
            nn.Linear(2 * c.hidden, c.hidden), nn.ReLU(), nn.Linear(c.hidden, c.modes)
        )
        self.mode_embedding = nn.Parameter(torch.randn(c.modes, c.decoder_hidden) * 0.5)
        self.init_decoder = nn.Linear(2 * c.hidden, c.decoder_hidden)
        self.key = nn.Linear(c.hidden, c.attention)
        # decoder GRU cell (written out so that the input map of the attention summary,
        # linear, is applied once to the encoder states instead of at every step)
        self.dec_hist = nn.Linear(c.hidden, 3 * c.decoder_hidden)
        self.dec_state = nn.Linear(4, 3 * c.decoder_hidden, bias=False)
        self.dec_hidden = nn.Linear(c.decoder_hidden, 3 * c.decoder_hidden)
        # per decoder step: control (2), Q's Cholesky factor (3), next attention query
        self.out = nn.Linear(c.decoder_hidden, 5 + c.attention)
        with torch.no_grad():
            self.out.weight.mul_(0.1)
            self.out.bias.zero_()
            # softplus(0.5) ~ 1 m/s^2 of acceleration noise to start with
            self.out.bias[2] = 0.5
            self.out.bias[4] = 0.5
        f, g = ekf.transition(c.dt)
        self.register_buffer("f_mat", f, persistent=False)
        self.register_buffer("g_mat", g, persistent=False)

    def forward(self, raw, kind, nb, bandwidth, target):
        """raw ``[M, T, C]``, kind ``[M]``, nb ``[M, K1]``, bandwidth ``[M]``, target ``[B]``.

        Returns ``pos [B, L, H, 2]`` and ``cov [B, L, H, 2, 2]`` in each target's
        frame (origin at its position at t, x along its heading), ``logits [B, L]``.
        """
        c = self.cfg
        # History steps before anyone's first presence (the front that a family's
        # shorter history masks) leave every encoder state at zero and are masked out
        # of the decoder's attention: dropping them changes nothing but the cost.
        present = (raw[:, :, R_PRESENT] > 0.5).any(0)
        first = int(present.to(torch.int8).argmax()) if bool(present.any()) else 0
        if first:
            raw = raw[:, first:]
        feats, mask, weight = edge_features(raw, kind, nb, bandwidth)
        states = self.encoder(feats, mask, weight, nb)  # [M, T, H]
        last = states[:, -1]
        j = nb.clamp(min=0)
        # context from the neighbours' final states, graph of time t
        ctx_mask = mask[-1].clone()
        ctx = self.context(
            _gather(last, _gather(j, target)), _gather(last, target), weight[-1, target],
            ctx_mask[target],
        )  # fmt: skip
        enc = torch.cat([last[target], ctx], -1)  # [B, 2H]
        logits = self.mode_head(enc)
        b, lm = target.shape[0], c.modes
        hist = states[target]  # [B, T, H]
        hist_mask = mask[:, target, 0].t()  # [B, T]
        keys_t = self.key(hist).transpose(1, 2)  # [B, A, T]
        hist_in = self.dec_hist(hist)  # [B, T, 3Hd]
        d = torch.tanh(self.init_decoder(enc)[:, None] + self.mode_embedding[None])  # [B, L, Hd]
        d = d.reshape(b * lm, -1)
        trow = raw[target, -1]
        cs, sn = torch.cos(trow[:, R_HEAD]), torch.sin(trow[:, R_HEAD])
        v0x, v0y = _rotate(trow[:, R_VX], trow[:, R_VY], cs, sn)
        vel = torch.stack([v0x, v0y], -1).repeat_interleave(lm, 0)  # [B*L, 2]
        pos = torch.zeros_like(vel)
        neg = (~hist_mask)[:, None, :] * -1e9  # [B, 1, T]
        scale = 1.0 / math.sqrt(c.attention)
        out_pos, out_noise = [], []
        state_t = self.dec_state.weight.t()
        q = self.out(d)[:, 5:]
        for _ in range(-(-c.horizon // c.control_every)):
            score = torch.bmm(q.view(b, lm, -1), keys_t) * scale + neg  # [B, L, T]
            att = _softmax(score)  # (20)
            # (21): the attention-weighted encoder state, through the cell's input map
            gi = torch.bmm(att, hist_in).reshape(b * lm, -1)
            # + dec_state(pos, vel), accumulated into gi (a fresh tensor) in place
            gi.addmm_(torch.cat([pos / POS_SCALE, vel / VEL_SCALE], -1), state_t)
            gh = self.dec_hidden(d)
            hd = d.shape[-1]
            rz = torch.sigmoid(gi[:, : 2 * hd] + gh[:, : 2 * hd])
            r, z = rz[:, :hd], rz[:, hd:]
            d = (1 - z) * torch.tanh(gi[:, 2 * hd :] + r * gh[:, 2 * hd :]) + z * d
            o = self.out(d)
            q = o[:, 5:]
            u = c.max_accel * torch.tanh(o[:, :2] / c.max_accel)
            for _ in range(c.control_every):  # the control is held over these 0.2 s steps
                if len(out_pos) == c.horizon:
                    break
                pos, vel = ekf.step_state(pos, vel, u, c.dt)  # (22)
                out_pos.append(pos)
                out_noise.append(o[:, 2:5])
        pos_t = torch.stack(out_pos, 1).reshape(b, lm, c.horizon, 2)
        # (23): the EKF time update of the covariance; the model is linear, so the
        # recursion is unrolled into one matmul over the horizon (ekf.py)
        q11, q12, q22 = ekf.q_from_cholesky(torch.stack(out_noise, 1), c.min_noise_std)  # [B*L, H]
        cov_t = ekf.position_covariance_closed_form(
            q11, q12, q22, c.initial_pos_std, c.initial_vel_std, dt=c.dt
        )
        cov_t = cov_t.reshape(b, lm, c.horizon, 2, 2)
        if c.cov_scale != 1.0:
            cov_t = cov_t * c.cov_scale
        return pos_t, cov_t, logits


def batch_tensors(scenes) -> dict[str, torch.Tensor]:
    """A SceneSet (numpy) -> the model's input tensors, plus the future in target frames."""
    raw = torch.from_numpy(scenes.raw).float()
    tgt = torch.from_numpy(scenes.target_node).long()
    out = {
        "raw": raw,
        "kind": torch.from_numpy(scenes.kind).long(),
        "nb": torch.from_numpy(scenes.neighbours).long(),
        "bandwidth": torch.from_numpy(scenes.bandwidth).float(),
        "target": tgt,
    }
    fut = torch.from_numpy(scenes.future).float()  # [B, H, 2] world
    out["future"] = to_target_frame(fut, raw[tgt, -1])
    return out


def to_target_frame(xy_world: torch.Tensor, state_t: torch.Tensor) -> torch.Tensor:
    """``[B, ..., 2]`` world positions -> the frame of each target at t (``state_t [B, C]``)."""
    shape = (-1,) + (1,) * (xy_world.dim() - 2)
    c = torch.cos(state_t[:, R_HEAD]).view(shape)
    s = torch.sin(state_t[:, R_HEAD]).view(shape)
    dx = xy_world[..., 0] - state_t[:, R_X].view(shape)
    dy = xy_world[..., 1] - state_t[:, R_Y].view(shape)
    x, y = _rotate(dx, dy, c, s)
    return torch.stack([x, y], -1)


def baseline_predictions(
    raw: torch.Tensor, target: torch.Tensor, horizon: int = HORIZON, dt=ekf.DT
):
    """Constant velocity and constant acceleration from the last observed state, target frame.

    Returns ``cv [B, H, 2]``, ``ca [B, H, 2]``.
    """
    trow = raw[target, -1]
    cs, sn = torch.cos(trow[:, R_HEAD]), torch.sin(trow[:, R_HEAD])
    vx, vy = _rotate(trow[:, R_VX], trow[:, R_VY], cs, sn)
    ax, ay = _rotate(trow[:, R_AX], trow[:, R_AY], cs, sn)
    t = torch.arange(1, horizon + 1, dtype=raw.dtype) * dt
    cv = torch.stack([vx[:, None] * t, vy[:, None] * t], -1)
    ca = cv + 0.5 * torch.stack([ax[:, None] * t * t, ay[:, None] * t * t], -1)
    return cv, ca


__all__ = [
    "MAX_HISTORY",
    "ModelConfig",
    "Predictor",
    "baseline_predictions",
    "batch_tensors",
    "edge_features",
    "to_target_frame",
]
