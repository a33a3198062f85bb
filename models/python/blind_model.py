"""PyTorch reference of the BLInD driver-intent network (paper, Method section).

Three graphs share one contract (see models/README.md):

    Encoder   speed f32 [B,12] m/s, curvature f32 [B,12] 1/m, indicator i64 [B,12],
              vehicle_type i64 [B]                                  -> tokens f32 [B,37,64]
    ARHead    tokens f32 [1,37,64] -> mode_prob f32 [1,K], speed_bin i64 [1,K,T],
              curvature_bin i64 [1,K,T]
    FlowHead  tokens f32 [1,37,64], x_t f32 [K,T,2], t f32 [K]       -> velocity f32 [K,T,2]

Everything a consumer needs to interpret outputs (bins, dt, scaling) is defined
here once and copied into the .onnx metadata by export.py.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import euler

# ---------------------------------------------------------------------------
# Contract constants
# ---------------------------------------------------------------------------
D_MODEL = 64
HEADS = 4
FFN_DIM = 256
HISTORY_LEN = 12  # samples, oldest first, the last one is "now"
HISTORY_DT_S = 0.1  # 10 Hz history
STEPS = 10  # future waypoints / decode steps
STEP_S = 0.2  # seconds between future waypoints (0.2 ... 2.0 s)
HORIZON_S = STEPS * STEP_S
MODES = 16  # M intent modes (the default; a checkpoint carries its own, see build_models)
K = 10  # decoded modes (AR) / flow candidates
ANCHOR_FEATURES = 3  # ARHead(anchor_input=True): extra GRU inputs per decode step, see _Lateral
EULER_STEPS = 10
# The sampler's time grid (ONNX metadata blind.euler_schedule, read by the compiler):
# t_i = 1 - (1 - i/N)^2, long steps near the base and short ones near the data. With the
# same 10 velocity evaluations it lowers the compiled flow head's minFDE@10 by 10-21 % against
# t_i = i/N on the evaluation sets (models/README.md, models/training/README.md).
EULER_SCHEDULE = "power:2"
N_SPEED_BINS = 64
N_CURV_BINS = 256
SPEED_MAX = 40.0  # m/s, speed bins span [0, SPEED_MAX]
CURV_MAX = 0.25  # 1/m, curvature bins span [-CURV_MAX, CURV_MAX]
CURV_SINH_A = 4.0  # non-uniformity of the curvature bins
N_VEHICLE_TYPES = 4  # 0 car, 1 van, 2 truck, 3 bus
N_INDICATOR = 3  # 0 off, 1 left, 2 right
# Flow head works on the ego-frame trajectory (x forward, y left, metres)
# divided per axis by TRAJ_SCALE: x_t[..., 0] = x / 40, x_t[..., 1] = y / 5.
TRAJ_SCALE = (40.0, 5.0)
# Input normalisation inside the encoder graph.
SPEED_NORM = 40.0
CURV_NORM = 0.25


# ---------------------------------------------------------------------------
# Bins (float64; the AR head emits indices into these)
# ---------------------------------------------------------------------------
def speed_bin_edges() -> np.ndarray:
    """65 uniform edges over [0, 40] m/s."""
    return np.arange(N_SPEED_BINS + 1, dtype=np.float64) * (SPEED_MAX / N_SPEED_BINS)


def speed_bin_centers() -> np.ndarray:
    """64 centres (i + 0.5) * 40 / 64 m/s."""
    return (np.arange(N_SPEED_BINS, dtype=np.float64) + 0.5) * (SPEED_MAX / N_SPEED_BINS)


def speed_bin_values() -> np.ndarray:
    """What each speed bin decodes to (m/s): its centre, except bin 0, which decodes to 0.

    Bin 0 spans [0, 0.625) m/s and is mostly standstill: in the NGSIM train split 41 % of the
    future speeds fall in it, 85 % of those below 0.05 m/s (median 0, mean 0.04 m/s). Its
    centre, 0.3125 m/s, would move a stopped vehicle 0.6 m in 2 s. The other bins' mean
    speeds are within 0.07 m/s of their centres. Exported as `blind.speed_bin_values`.
    """
    v = speed_bin_centers()
    v[0] = 0.0
    return v


def curvature_bin_edges() -> np.ndarray:
    """257 edges e_j = 0.25 * sinh(a u_j) / sinh(a), u_j uniform on [-1, 1], a = 4.

    Finest near zero (width ~2.9e-4 1/m), coarsest at the ends (~7.8e-3 1/m);
    the middle edge is exactly 0 and the set is antisymmetric.
    """
    u = np.linspace(-1.0, 1.0, N_CURV_BINS + 1, dtype=np.float64)
    e = CURV_MAX * np.sinh(CURV_SINH_A * u) / math.sinh(CURV_SINH_A)
    e = 0.5 * (e - e[::-1])  # exact antisymmetry
    e[0], e[-1] = -CURV_MAX, CURV_MAX
    return e


def curvature_bin_centers() -> np.ndarray:
    """256 midpoints of curvature_bin_edges()."""
    e = curvature_bin_edges()
    return 0.5 * (e[:-1] + e[1:])


def speed_to_bin(v: np.ndarray) -> np.ndarray:
    return np.clip(np.floor(np.asarray(v) / (SPEED_MAX / N_SPEED_BINS)), 0, N_SPEED_BINS - 1).astype(np.int64)


def curvature_to_bin(k: np.ndarray) -> np.ndarray:
    e = curvature_bin_edges()
    return np.clip(np.searchsorted(e, np.asarray(k), side="right") - 1, 0, N_CURV_BINS - 1).astype(np.int64)


# ---------------------------------------------------------------------------
# Encoder
# ---------------------------------------------------------------------------
_SPEED_VALUES = torch.tensor(speed_bin_values(), dtype=torch.float32).unsqueeze(1)  # [64,1]
_CURV_CENTERS = torch.tensor(curvature_bin_centers(), dtype=torch.float32).unsqueeze(1)  # [256,1]

# How the AR decode picks each step's curvature bin from its logits (models/README.md):
# "argmax", the most probable bin (the paper's greedy decode), or "expected", the bin whose
# centre is nearest the curvature the logits' softmax expects. Where a mode's next curvature
# is spread over many fine bins beside a sharp peak near zero (a lane change that may start
# now or a little later), the argmax is the peak and the decode stays near the straight
# path; the expected curvature follows the mass (docs/aeb.md, "The curvature decode").
CURVATURE_DECODES = ("argmax", "expected")
CURVATURE_DECODE = "expected"  # the shipped graphs' rule


def curvature_choice(rule: str, logits: torch.Tensor) -> torch.Tensor:
    """The curvature bins [...] the decode rule picks from curvature logits [..., 256]. The
    "expected" rule is written with ops the compiler lowers: Mul and ReduceSum for the
    expectation (not a product, so that the int8 head policy still sees the logits reach a
    decision) and the argmax of minus the squared distance to each centre (no ArgMin, no
    Abs)."""
    if rule == "argmax":
        return torch.argmax(logits, dim=-1)
    if rule != "expected":
        raise ValueError(f"curvature decode {rule!r}: expected one of {', '.join(CURVATURE_DECODES)}")
    centers = _CURV_CENTERS.squeeze(1)
    e = (torch.softmax(logits, dim=-1) * centers).sum(dim=-1, keepdim=True)  # [..., 1]
    d = centers - e
    return torch.argmax(-(d * d), dim=-1)


def curvature_margin(rule: str, logits: torch.Tensor) -> float:
    """How far the rule's choice is from a tie, the smallest over the rows of logits: the
    gap between the best and the runner-up logit ("argmax"), or the distance (1/m) of the
    expected curvature from the nearest midpoint of two neighbouring centres ("expected")."""
    if rule == "argmax":
        top2 = torch.topk(logits, 2, dim=-1).values
        return float((top2[..., 0] - top2[..., 1]).min())
    centers = _CURV_CENTERS.squeeze(1).double()
    e = (torch.softmax(logits.double(), dim=-1) * centers).sum(-1, keepdim=True)
    mids = 0.5 * (centers[1:] + centers[:-1])
    return float((mids - e).abs().min())


class FFN(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc1 = nn.Linear(D_MODEL, FFN_DIM)
        self.fc2 = nn.Linear(FFN_DIM, D_MODEL)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))  # exact (erf) GELU


class EncoderBlock(nn.Module):
    """Pre-LN: x += MHA(LN(x)); x += FFN(LN(x))."""

    def __init__(self) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(D_MODEL)
        self.attn = nn.MultiheadAttention(D_MODEL, HEADS, batch_first=True)
        self.ln2 = nn.LayerNorm(D_MODEL)
        self.ffn = FFN()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.ln1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.ffn(self.ln2(x))


class Encoder(nn.Module):
    """History -> 37 tokens.

    Token order: for each step i = 0..11 (oldest first) the speed, curvature and
    indicator tokens of that step (token 3*i + v, v = 0 speed, 1 curvature,
    2 indicator), then the vehicle-type token (token 36).
    """

    def __init__(self, n_blocks: int = 4) -> None:
        super().__init__()
        self.speed_proj = nn.Linear(1, D_MODEL)
        self.curv_proj = nn.Linear(1, D_MODEL)
        self.indicator_emb = nn.Embedding(N_INDICATOR, D_MODEL)
        self.vehicle_emb = nn.Embedding(N_VEHICLE_TYPES, D_MODEL)
        self.var_emb = nn.Parameter(torch.randn(3, D_MODEL) * 0.02)
        self.time_emb = nn.Parameter(torch.randn(HISTORY_LEN, D_MODEL) * 0.02)
        self.blocks = nn.ModuleList(EncoderBlock() for _ in range(n_blocks))
        self.ln_f = nn.LayerNorm(D_MODEL)

    def forward(
        self,
        speed: torch.Tensor,
        curvature: torch.Tensor,
        indicator: torch.Tensor,
        vehicle_type: torch.Tensor,
    ) -> torch.Tensor:
        b = speed.shape[0]
        s = self.speed_proj((speed / SPEED_NORM).unsqueeze(-1))  # [B,12,64]
        c = self.curv_proj((curvature / CURV_NORM).unsqueeze(-1))
        i = self.indicator_emb(indicator)
        steps = torch.stack((s, c, i), dim=2)  # [B,12,3,64]
        steps = steps + self.var_emb.unsqueeze(0) + self.time_emb.unsqueeze(1)
        steps = steps.reshape(b, HISTORY_LEN * 3, D_MODEL)
        veh = self.vehicle_emb(vehicle_type).unsqueeze(1)  # [B,1,64]
        x = torch.cat((steps, veh), dim=1)  # [B,37,64]
        for blk in self.blocks:
            x = blk(x)
        return self.ln_f(x)


# ---------------------------------------------------------------------------
# Autoregressive head
# ---------------------------------------------------------------------------
class _Lateral:
    """The decode-step inputs of ARHead(anchor_input=True), none for a head without them:
    the mode's anchor lateral offset at this step's waypoint and at 2 s, and the lateral
    offset that the bins fed to the decoder so far drive to (an arc per step as in
    integrate_arcs, 0 before the first), all over TRAJ_SCALE[1]. With them the decoder sees
    how far its own path is from where its mode's anchor goes, at every step."""

    def __init__(self, ar: "ARHead", mode_idx: torch.Tensor) -> None:
        self.on = ar.anchor_input
        if self.on:
            # F.embedding for the lookups: it exports as Gather (indexing would be GatherND).
            self.anc = F.embedding(mode_idx, ar.anchor_y)  # [..., T]
            self.y = torch.zeros(mode_idx.shape)
            self.theta = torch.zeros(mode_idx.shape)

    def features(self, j: int) -> tuple[torch.Tensor, ...]:
        if not self.on:
            return ()
        return (torch.stack((self.anc[..., j], self.anc[..., STEPS - 1], self.y / TRAJ_SCALE[1]), dim=-1),)

    def advance(self, s_bin: torch.Tensor, c_bin: torch.Tensor) -> None:
        """Drives the step of speed bin s_bin and curvature bin c_bin (shaped as mode_idx)."""
        if not self.on:
            return
        s = F.embedding(s_bin, _SPEED_VALUES).squeeze(-1) * STEP_S
        dth = F.embedding(c_bin, _CURV_CENTERS).squeeze(-1) * s
        self.y = self.y + s * torch.sin(self.theta + 0.5 * dth)
        self.theta = self.theta + dth


class ARHead(nn.Module):
    """Top-K intent modes, then a greedy GRU decode of T speed/curvature bins per mode.

    use_nn_gru=True runs the same recurrence through nn.GRU (seq_len 1 per step),
    which exports to the ONNX GRU op; its parameters have the same layout as the
    GRUCell's (load_gru_cell_weights copies them).
    """

    def __init__(
        self, use_nn_gru: bool = False, modes: int = MODES, anchor_input: bool = False,
        curvature_decode: str = CURVATURE_DECODE,
    ) -> None:
        super().__init__()
        if curvature_decode not in CURVATURE_DECODES:
            raise ValueError(f"curvature decode {curvature_decode!r}: expected one of {', '.join(CURVATURE_DECODES)}")
        self.use_nn_gru = use_nn_gru
        self.modes = modes
        self.anchor_input = anchor_input
        self.curvature_decode = curvature_decode
        self.ctx_proj = nn.Linear(D_MODEL, D_MODEL)
        self.mode_head = nn.Linear(D_MODEL, modes)
        self.mode_emb = nn.Embedding(modes, D_MODEL)
        self.h0_proj = nn.Linear(2 * D_MODEL, D_MODEL)
        self.speed_emb = nn.Embedding(N_SPEED_BINS + 1, D_MODEL)  # row 64 = start
        self.curv_emb = nn.Embedding(N_CURV_BINS + 1, D_MODEL)  # row 256 = start
        n_in = 4 * D_MODEL + (ANCHOR_FEATURES if anchor_input else 0)
        if use_nn_gru:
            self.gru = nn.GRU(n_in, D_MODEL)
        else:
            self.gru = nn.GRUCell(n_in, D_MODEL)
        if anchor_input:
            # Each mode's anchor: its lateral offset (m) at the T waypoints over TRAJ_SCALE[1]
            # (train.py --anchor-input fills it in; a buffer, so it travels in the checkpoint).
            self.register_buffer("anchor_y", torch.zeros(modes, STEPS))
        self.speed_head = nn.Linear(D_MODEL, N_SPEED_BINS)
        self.speed_cond_emb = nn.Embedding(N_SPEED_BINS, D_MODEL)
        self.curv_head = nn.Linear(2 * D_MODEL, N_CURV_BINS)

    def load_gru_cell_weights(self, cell_head: "ARHead") -> None:
        """Copy all weights of a GRUCell head into this nn.GRU head."""
        sd = {}
        for k, v in cell_head.state_dict().items():
            if k.startswith("gru."):
                k = k + "_l0"
            sd[k] = v
        self.load_state_dict(sd)

    def step(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        if self.use_nn_gru:
            _, hn = self.gru(x.unsqueeze(0), h.unsqueeze(0))
            return hn.squeeze(0)
        return self.gru(x, h)

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ctx = F.gelu(self.ctx_proj(tokens.mean(dim=1)))  # [1,64]
        probs = torch.softmax(self.mode_head(ctx), dim=-1)  # [1,M]
        mode_prob, mode_idx = torch.topk(probs, K, dim=-1)  # [1,K], descending
        mode = self.mode_emb(mode_idx.reshape(K))  # [K,64]
        ctx_k = ctx.expand(K, D_MODEL)
        h = torch.tanh(self.h0_proj(torch.cat((ctx_k, mode), dim=-1)))
        prev_s = torch.full((K,), N_SPEED_BINS, dtype=torch.long)
        prev_c = torch.full((K,), N_CURV_BINS, dtype=torch.long)
        lat = _Lateral(self, mode_idx.reshape(K))
        speeds, curvs = [], []
        for j in range(STEPS):
            x = torch.cat((self.speed_emb(prev_s), self.curv_emb(prev_c), mode, ctx_k, *lat.features(j)), dim=-1)
            h = self.step(x, h)
            s = torch.argmax(self.speed_head(h), dim=-1)
            c = curvature_choice(self.curvature_decode, self.curv_head(torch.cat((h, self.speed_cond_emb(s)), dim=-1)))
            speeds.append(s)
            curvs.append(c)
            prev_s, prev_c = s, c
            lat.advance(s, c)
        speed_bin = torch.stack(speeds, dim=1).unsqueeze(0)  # [1,K,T]
        curvature_bin = torch.stack(curvs, dim=1).unsqueeze(0)
        return mode_prob, speed_bin, curvature_bin

    @torch.no_grad()
    def decode_margins(self, tokens: torch.Tensor) -> dict[str, float]:
        """Smallest gap between the chosen and the runner-up score at every discrete
        choice: top-K ranks incl. the K-th vs the (K+1)-th, every argmax, and under the
        "expected" curvature rule the expected curvature's distance from a tie
        (curvature_margin). Large margins mean other implementations will pick the same
        indices."""
        ctx = F.gelu(self.ctx_proj(tokens.mean(dim=1)))
        probs = torch.softmax(self.mode_head(ctx), dim=-1)
        sp = torch.sort(probs, dim=-1, descending=True).values[0]
        topk_gap = float((sp[: K] - sp[1 : K + 1]).min())
        _, mode_idx = torch.topk(probs, K, dim=-1)
        mode = self.mode_emb(mode_idx.reshape(K))
        ctx_k = ctx.expand(K, D_MODEL)
        h = torch.tanh(self.h0_proj(torch.cat((ctx_k, mode), dim=-1)))
        prev_s = torch.full((K,), N_SPEED_BINS, dtype=torch.long)
        prev_c = torch.full((K,), N_CURV_BINS, dtype=torch.long)
        lat = _Lateral(self, mode_idx.reshape(K))
        gap = math.inf
        curv_gap = math.inf  # the "expected" rule's margin (1/m); inf under "argmax"
        for j in range(STEPS):
            x = torch.cat((self.speed_emb(prev_s), self.curv_emb(prev_c), mode, ctx_k, *lat.features(j)), dim=-1)
            h = self.step(x, h)
            sl = self.speed_head(h)
            top2 = torch.topk(sl, 2, dim=-1).values
            gap = min(gap, float((top2[:, 0] - top2[:, 1]).min()))
            s = torch.argmax(sl, dim=-1)
            cl = self.curv_head(torch.cat((h, self.speed_cond_emb(s)), dim=-1))
            if self.curvature_decode == "argmax":
                gap = min(gap, curvature_margin("argmax", cl))
            else:
                curv_gap = min(curv_gap, curvature_margin(self.curvature_decode, cl))
            prev_s, prev_c = s, curvature_choice(self.curvature_decode, cl)
            lat.advance(prev_s, prev_c)
        return {"topk_prob_gap": topk_gap, "argmax_logit_gap": gap, "expected_curvature_gap": curv_gap}


# ---------------------------------------------------------------------------
# Flow-matching head
# ---------------------------------------------------------------------------
class Attention(nn.Module):
    """Hand-written multi-head attention: separate q/k/v/out Linear layers and
    F.scaled_dot_product_attention (4 heads of 16, default 1/sqrt(16) scale)."""

    def __init__(self) -> None:
        super().__init__()
        self.q = nn.Linear(D_MODEL, D_MODEL)
        self.k = nn.Linear(D_MODEL, D_MODEL)
        self.v = nn.Linear(D_MODEL, D_MODEL)
        self.out = nn.Linear(D_MODEL, D_MODEL)

    def forward(self, x: torch.Tensor, mem: torch.Tensor) -> torch.Tensor:
        b, lq, _ = x.shape
        lk = mem.shape[1]
        dh = D_MODEL // HEADS
        q = self.q(x).reshape(b, lq, HEADS, dh).transpose(1, 2)
        k = self.k(mem).reshape(b, lk, HEADS, dh).transpose(1, 2)
        v = self.v(mem).reshape(b, lk, HEADS, dh).transpose(1, 2)
        o = F.scaled_dot_product_attention(q, k, v)
        return self.out(o.transpose(1, 2).reshape(b, lq, D_MODEL))


class FlowBlock(nn.Module):
    """x += CrossAttn(LN(x), tokens); x += SelfAttn(LN(x)); x += FFN(LN(x))."""

    def __init__(self) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(D_MODEL)
        self.cross = Attention()
        self.ln2 = nn.LayerNorm(D_MODEL)
        self.self_attn = Attention()
        self.ln3 = nn.LayerNorm(D_MODEL)
        self.ffn = FFN()

    def forward(self, x: torch.Tensor, mem: torch.Tensor) -> torch.Tensor:
        x = x + self.cross(self.ln1(x), mem)
        h = self.ln2(x)
        x = x + self.self_attn(h, h)
        return x + self.ffn(self.ln3(x))


class FlowHead(nn.Module):
    """Rectified-flow velocity field over the scaled trajectory x_t [K,10,2].

    Convention: x_t = (1 - t) x0 + t x1 with x0 the base (zero or Gaussian) and
    x1 the data (trajectory / TRAJ_SCALE); velocity estimates x1 - x0; the
    sampler integrates t = 0 -> 1 in EULER_STEPS Euler steps of euler.euler_grid.
    """

    TIME_FREQ_MAX = 1000.0  # sinusoidal features of t * 1000, DiT style

    def __init__(self, n_blocks: int = 2) -> None:
        super().__init__()
        half = D_MODEL // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("time_freqs", freqs * self.TIME_FREQ_MAX)
        self.wp_proj = nn.Linear(2, D_MODEL)
        self.step_emb = nn.Parameter(torch.randn(STEPS, D_MODEL) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(D_MODEL, D_MODEL), nn.SiLU(), nn.Linear(D_MODEL, D_MODEL))
        self.blocks = nn.ModuleList(FlowBlock() for _ in range(n_blocks))
        self.ln_f = nn.LayerNorm(D_MODEL)
        self.out = nn.Linear(D_MODEL, 2)

    def forward(self, tokens: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        k = x_t.shape[0]
        mem = tokens.expand(k, tokens.shape[1], D_MODEL)
        args = t.unsqueeze(-1) * self.time_freqs  # [K,32]
        temb = self.time_mlp(torch.cat((torch.sin(args), torch.cos(args)), dim=-1))  # [K,64]
        x = self.wp_proj(x_t) + self.step_emb + temb.unsqueeze(1)  # [K,10,64]
        for blk in self.blocks:
            x = blk(x, mem)
        return self.out(self.ln_f(x))


AR_INIT_GAIN = 8.0


def _modes_of(ckpt: dict) -> int:
    return int(ckpt["ar_head"]["mode_head.weight"].shape[0])


def build_models(
    seed: int = 0, weights: str | None = None, modes: int | None = None, anchor_input: bool | None = None,
    curvature_decode: str = CURVATURE_DECODE,
) -> dict[str, nn.Module]:
    """The models in eval mode: random-init for a seed (deterministic), or the
    trained weights of a checkpoint written by train.py (``weights``).

    ``modes``: the AR head's mode count M; by default the checkpoint's (MODES
    without one). A count other than the checkpoint's starts the mode classifier
    and the mode embeddings afresh (train.py --modes), every other weight loaded.
    ``anchor_input``: ARHead(anchor_input=...); by default whether the checkpoint's head has
    it. Turned on for a checkpoint without it, the GRU's input weights for the anchor inputs
    start at zero (the head decodes as the checkpoint's until trained) and anchor_y at zero
    (train.py fills it in). ``curvature_decode``: the AR decode's curvature rule
    (CURVATURE_DECODES), a choice at inference, not a weight."""
    ckpt = None if weights is None else torch.load(weights, map_location="cpu", weights_only=True)
    if modes is None:
        modes = MODES if ckpt is None else _modes_of(ckpt)
    if anchor_input is None:
        anchor_input = ckpt is not None and "anchor_y" in ckpt["ar_head"]
    torch.manual_seed(seed)
    enc = Encoder().eval()
    ar = ARHead(modes=modes, anchor_input=anchor_input, curvature_decode=curvature_decode).eval()
    flow = FlowHead().eval()
    if weights is None:
        # Untrained logits are nearly flat, so top-k ranks and argmaxes would sit
        # within ~1e-4 of a tie; scale the output layers so that the discrete
        # choices have clear margins and any correct implementation agrees on them.
        with torch.no_grad():
            for lin in (ar.mode_head, ar.speed_head, ar.curv_head):
                lin.weight.mul_(AR_INIT_GAIN)
                lin.bias.mul_(AR_INIT_GAIN)
    else:
        enc.load_state_dict(ckpt["encoder"])
        own = ar.state_dict()
        loaded = dict(ckpt["ar_head"])
        w = loaded["gru.weight_ih"]
        if anchor_input and "anchor_y" not in loaded:
            loaded["gru.weight_ih"] = torch.cat((w, torch.zeros(w.shape[0], ANCHOR_FEATURES)), dim=1)
            loaded["anchor_y"] = own["anchor_y"]
        fresh = {k for k, v in loaded.items() if k in own and own[k].shape != v.shape}
        if fresh:
            print(f"{weights}: {_modes_of(ckpt)} modes, the model {modes}: "
                  f"{', '.join(sorted(fresh))} start afresh")
        ar.load_state_dict({k: own[k] if k in fresh else v for k, v in loaded.items()})
        flow.load_state_dict(ckpt["flow_head"])
    ar_gru = ARHead(use_nn_gru=True, modes=modes, anchor_input=anchor_input, curvature_decode=curvature_decode).eval()
    ar_gru.load_gru_cell_weights(ar)
    return {"encoder": enc, "ar_head": ar, "flow_head": flow, "ar_head_nngru": ar_gru}


# ---------------------------------------------------------------------------
# Training and batched evaluation (same parameters as the inference graphs;
# not exported)
# ---------------------------------------------------------------------------
def integrate_arcs(speed: torch.Tensor, curvature: torch.Tensor) -> torch.Tensor:
    """[..., T] per-step speeds (m/s) and curvatures (1/m) -> [..., T, 2] waypoints.

    Step j drives the arc of length speed_j * STEP_S with curvature_j from the
    previous pose, starting at the origin heading +x (the chord of the arc has
    length s * sinc(dtheta / 2) and direction heading + dtheta / 2), as the
    Rust integrator does.
    """
    s = speed * STEP_S
    dtheta = curvature * s
    heading = torch.cumsum(dtheta, dim=-1) - dtheta  # heading at the start of each step
    half = 0.5 * dtheta
    chord = s * torch.sinc(half / math.pi)
    direction = heading + half
    x = torch.cumsum(chord * torch.cos(direction), dim=-1)
    y = torch.cumsum(chord * torch.sin(direction), dim=-1)
    return torch.stack((x, y), dim=-1)


def ar_context(ar: ARHead, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ctx [B,64] and mode logits [B,M] of ARHead.forward."""
    ctx = F.gelu(ar.ctx_proj(tokens.mean(dim=1)))
    return ctx, ar.mode_head(ctx)


def _gru_cell(ar: ARHead, gi: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """One GRUCell step of `ar.gru` from its input-gate terms `gi` (input projection plus
    bias) and the state `h`."""
    gh = F.linear(h, ar.gru.weight_hh, ar.gru.bias_hh)
    i_r, i_z, i_n = gi.chunk(3, dim=-1)
    h_r, h_z, h_n = gh.chunk(3, dim=-1)
    r = torch.sigmoid(i_r + h_r)
    z = torch.sigmoid(i_z + h_z)
    n = torch.tanh(i_n + r * h_n)
    return (1.0 - z) * n + z * h


def _input_weights(ar: ARHead) -> tuple[torch.Tensor, ...]:
    """`ar.gru`'s input weight [192,256] split by input part: speed embedding, curvature
    embedding, mode embedding, ctx ([192,64] each)."""
    return ar.gru.weight_ih[:, : 4 * D_MODEL].split(D_MODEL, dim=1)


def _anchor_weight(ar: ARHead) -> torch.Tensor:
    """`ar.gru`'s input weight for the _Lateral inputs [192,ANCHOR_FEATURES] (anchor_input heads)."""
    return ar.gru.weight_ih[:, 4 * D_MODEL :]


def _bin_gates(ar: ARHead, w_s: torch.Tensor, w_c: torch.Tensor, prev_s: torch.Tensor, prev_c: torch.Tensor) -> torch.Tensor:
    """The input-gate terms of the previous speed and curvature bins, with the input bias."""
    return F.linear(ar.speed_emb(prev_s), w_s) + F.linear(ar.curv_emb(prev_c), w_c, ar.gru.bias_ih)


def ar_teacher_forced(
    ar: ARHead, ctx: torch.Tensor, modes: torch.Tensor, speed_bin: torch.Tensor, curvature_bin: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Teacher-forced decode of the given modes.

    ctx [B,64] (ar_context); modes [B,M'] mode indices; speed_bin,
    curvature_bin [B,T] ground-truth bins. Returns speed logits [B,M',T,64] and
    curvature logits [B,M',T,256] (conditioned on the ground-truth speed bin of
    the step).

    Mathematically the GRUCell recurrence of ARHead.forward with the previous
    ground-truth bins as inputs; the input projection is split by input part
    (speed emb, curvature emb, mode emb, ctx) so the parts shared by all modes
    are computed once.
    """
    assert not ar.use_nn_gru
    b, t_steps = speed_bin.shape
    m = modes.shape[1]
    d = D_MODEL
    mode = ar.mode_emb(modes)  # [B,M',64]
    h = torch.tanh(ar.h0_proj(torch.cat((ctx.unsqueeze(1).expand(b, m, d), mode), dim=-1)))  # [B,M',64]
    start_s = torch.full((b, 1), N_SPEED_BINS, dtype=torch.long)
    start_c = torch.full((b, 1), N_CURV_BINS, dtype=torch.long)
    prev_s = torch.cat((start_s, speed_bin[:, :-1]), dim=1)  # [B,T]
    prev_c = torch.cat((start_c, curvature_bin[:, :-1]), dim=1)
    w_s, w_c, w_m, w_x = _input_weights(ar)
    gi_step = _bin_gates(ar, w_s, w_c, prev_s, prev_c)  # [B,T,192]
    gi_mode = F.linear(mode, w_m) + F.linear(ctx, w_x).unsqueeze(1)  # [B,M',192]
    # The lateral inputs: the ground truth's prefix drives the same path for every mode.
    lat = _Lateral(ar, modes)
    hs = []
    for j in range(t_steps):
        gi = gi_step[:, j].unsqueeze(1) + gi_mode
        for f in lat.features(j):
            gi = gi + F.linear(f, _anchor_weight(ar))
        h = _gru_cell(ar, gi, h)
        hs.append(h)
        lat.advance(speed_bin[:, j : j + 1].expand(b, m), curvature_bin[:, j : j + 1].expand(b, m))
    hs_t = torch.stack(hs, dim=2)  # [B,M',T,64]
    speed_logits = ar.speed_head(hs_t)
    w_ch, w_cs = ar.curv_head.weight[:, :d], ar.curv_head.weight[:, d:]
    cond = F.linear(ar.speed_cond_emb(speed_bin), w_cs, ar.curv_head.bias)  # [B,T,256]
    curv_logits = F.linear(hs_t, w_ch) + cond.unsqueeze(1)
    return speed_logits, curv_logits


def ar_own_inputs(
    ar: ARHead, ctx: torch.Tensor, modes: torch.Tensor, speed_bin: torch.Tensor, curvature_bin: torch.Tensor,
    p: float, gen: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """ar_teacher_forced for one mode per window (modes [B,1]) with scheduled sampling: the
    previous bins of each step after the first are, with probability p per window and step,
    the head's own greedy bins of the step before (as ARHead.forward picks them, no gradient
    through the choice) instead of the ground truth's. Same outputs as ar_teacher_forced;
    the curvature logits stay conditioned on the ground-truth speed bin."""
    assert not ar.use_nn_gru and modes.shape[1] == 1
    b, t_steps = speed_bin.shape
    d = D_MODEL
    mode = ar.mode_emb(modes[:, 0])  # [B,64]
    h = torch.tanh(ar.h0_proj(torch.cat((ctx, mode), dim=-1)))
    w_s, w_c, w_m, w_x = _input_weights(ar)
    gi_mode = F.linear(mode, w_m) + F.linear(ctx, w_x)
    w_ch, w_cs = ar.curv_head.weight[:, :d], ar.curv_head.weight[:, d:]
    prev_s = torch.full((b,), N_SPEED_BINS, dtype=torch.long)
    prev_c = torch.full((b,), N_CURV_BINS, dtype=torch.long)
    own = torch.rand(b, t_steps, generator=gen) < p
    lat = _Lateral(ar, modes[:, 0])
    speeds, curvs = [], []
    for j in range(t_steps):
        gi = _bin_gates(ar, w_s, w_c, prev_s, prev_c) + gi_mode
        for f in lat.features(j):
            gi = gi + F.linear(f, _anchor_weight(ar))
        h = _gru_cell(ar, gi, h)
        sl = ar.speed_head(h)
        ch = F.linear(h, w_ch)  # the curvature logits' term from h, shared by both conditionings
        cl = ch + F.linear(ar.speed_cond_emb(speed_bin[:, j]), w_cs, ar.curv_head.bias)
        speeds.append(sl)
        curvs.append(cl)
        if j + 1 < t_steps:
            with torch.no_grad():
                s_hat = sl.argmax(-1)
                c_hat = curvature_choice(ar.curvature_decode, ch + F.linear(ar.speed_cond_emb(s_hat), w_cs, ar.curv_head.bias))
            use = own[:, j + 1]
            prev_s = torch.where(use, s_hat, speed_bin[:, j])
            prev_c = torch.where(use, c_hat, curvature_bin[:, j])
            lat.advance(prev_s, prev_c)
    return torch.stack(speeds, dim=1).unsqueeze(1), torch.stack(curvs, dim=1).unsqueeze(1)


@torch.no_grad()
def ar_greedy_batched(ar: ARHead, tokens: torch.Tensor, k: int = K) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ARHead.forward for a batch: tokens [B,37,64] -> mode_prob [B,k],
    speed_bin [B,k,T], curvature_bin [B,k,T]."""
    ctx = F.gelu(ar.ctx_proj(tokens.mean(dim=1)))
    probs = torch.softmax(ar.mode_head(ctx), dim=-1)
    mode_prob, mode_idx = torch.topk(probs, k, dim=-1)
    speed_bin, curvature_bin = ar_greedy_modes(ar, ctx, mode_idx)
    return mode_prob, speed_bin, curvature_bin


@torch.no_grad()
def ar_greedy_modes(ar: ARHead, ctx: torch.Tensor, mode_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The greedy decode of ARHead.forward for given modes: ctx [B,64] (ar_context),
    mode_idx [B,M'] -> speed_bin, curvature_bin [B,M',T]."""
    b, k = mode_idx.shape
    mode = ar.mode_emb(mode_idx.reshape(b * k))
    ctx_k = ctx.unsqueeze(1).expand(b, k, D_MODEL).reshape(b * k, D_MODEL)
    h = torch.tanh(ar.h0_proj(torch.cat((ctx_k, mode), dim=-1)))
    prev_s = torch.full((b * k,), N_SPEED_BINS, dtype=torch.long)
    prev_c = torch.full((b * k,), N_CURV_BINS, dtype=torch.long)
    lat = _Lateral(ar, mode_idx.reshape(b * k))
    speeds, curvs = [], []
    for j in range(STEPS):
        x = torch.cat((ar.speed_emb(prev_s), ar.curv_emb(prev_c), mode, ctx_k, *lat.features(j)), dim=-1)
        h = ar.step(x, h)
        s = torch.argmax(ar.speed_head(h), dim=-1)
        c = curvature_choice(ar.curvature_decode, ar.curv_head(torch.cat((h, ar.speed_cond_emb(s)), dim=-1)))
        speeds.append(s)
        curvs.append(c)
        prev_s, prev_c = s, c
        lat.advance(s, c)
    return torch.stack(speeds, 1).reshape(b, k, STEPS), torch.stack(curvs, 1).reshape(b, k, STEPS)


def _attend(att: Attention, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Attention.forward with precomputed keys/values kv ([B,1,H,L,16] each,
    broadcast over the P candidates of x [B,P,Lq,64])."""
    b, p, lq, _ = x.shape
    dh = D_MODEL // HEADS
    q = att.q(x).reshape(b, p, lq, HEADS, dh).transpose(2, 3)  # [B,P,H,Lq,16]
    k, v = kv
    w = torch.softmax(torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(dh), dim=-1)
    o = torch.matmul(w, v)  # [B,P,H,Lq,16]
    return att.out(o.transpose(2, 3).reshape(b, p, lq, D_MODEL))


def _kv(att: Attention, mem: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    b, lk, _ = mem.shape
    dh = D_MODEL // HEADS
    k = att.k(mem).reshape(b, 1, lk, HEADS, dh).transpose(2, 3)
    v = att.v(mem).reshape(b, 1, lk, HEADS, dh).transpose(2, 3)
    return k, v


def flow_memory(flow: FlowHead, tokens: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Cross-attention keys/values of every flow block for tokens [B,37,64]."""
    return [_kv(blk.cross, tokens) for blk in flow.blocks]


def flow_velocity_batched(flow: FlowHead, mem_kv: list, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """FlowHead.forward for a batch: mem_kv = flow_memory(tokens [B,37,64]),
    x_t [B,P,T,2], t [B,P] -> velocity [B,P,T,2]. The cross-attention keys and
    values are computed once per window, not once per candidate."""
    args = t.unsqueeze(-1) * flow.time_freqs  # [B,P,32]
    temb = flow.time_mlp(torch.cat((torch.sin(args), torch.cos(args)), dim=-1))  # [B,P,64]
    x = flow.wp_proj(x_t) + flow.step_emb + temb.unsqueeze(2)  # [B,P,T,64]
    for blk, kv in zip(flow.blocks, mem_kv):
        x = x + _attend(blk.cross, blk.ln1(x), kv)
        h = blk.ln2(x)
        x = x + _self_attend(blk.self_attn, h)
        x = x + blk.ffn(blk.ln3(x))
    return flow.out(flow.ln_f(x))


def _self_attend(att: Attention, h: torch.Tensor) -> torch.Tensor:
    b, p, l, _ = h.shape
    return att(h.reshape(b * p, l, D_MODEL), h.reshape(b * p, l, D_MODEL)).reshape(b, p, l, D_MODEL)


@torch.no_grad()
def flow_sample_batched(flow: FlowHead, tokens: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
    """The sampler: Euler t = 0 -> 1 in EULER_STEPS steps of euler.euler_grid from bases
    x0 [B,P,T,2]; returns trajectories in metres [B,P,T,2]."""
    b, p = x0.shape[:2]
    mem_kv = flow_memory(flow, tokens)
    x = x0.clone()
    for ti, dt in euler.euler_grid(EULER_STEPS, EULER_SCHEDULE):
        t = torch.full((b, p), ti)
        x = x + dt * flow_velocity_batched(flow, mem_kv, x, t)
    return x * torch.tensor(TRAJ_SCALE)
