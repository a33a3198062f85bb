"""Train the BLInD encoder with both heads (paper, Method section), on CPU.

One shared Encoder, trained jointly with the AR head and the flow head:
loss = AR loss + flow_weight * flow loss.

AR head: each of the M modes (--modes, 16 by default) reconstructs the window's future without
gradients, and the mode with the lowest reconstruction error (mean waypoint
distance, ADE, of the integrated trajectory against the ground truth) is the
window's best mode. With --select free (the default) a mode's reconstruction
is its greedy decode, what it predicts at inference; with --select teacher it
is the teacher-forced decode's soft-expected speeds and curvatures
(softmax-weighted bin values), which follow the ground truth whatever the
mode and so barely tell the modes apart; with --select anchor it is a fixed
anchor trajectory per mode (k-means centres of the training futures relative to
constant-speed straight driving, class Anchors), which assigns each kind of
lateral manoeuvre to modes of its own. The best mode is then decoded teacher
forced (previous ground-truth speed / curvature bins as inputs, start rows at
step 0, curvature logits conditioned on the step's ground-truth speed bin);
only its speed and curvature cross-entropies propagate, and it is the label
of a mode-classification cross-entropy.

Flow head: rectified flow on x1 = future / TRAJ_SCALE: x0 ~ N(0, 1),
t ~ U(0, 1), x_t = (1 - t) x0 + t x1, target velocity x1 - x0, MSE;
--flow-pairs (t, x0) pairs per window, all on the same encoder tokens.

Validation (per dataset file): AR greedy decode of the top-10 modes,
flow 10 Euler steps from zero (candidate 0) and 9 N(0, 1) bases, and
CTRV (constant speed and curvature of the last history sample);
minADE / minFDE / miss rate (no candidate's final point within 2 m) at
k = 1 and k = 10, on all windows and on moving ones (speed now >= 2 m/s).

Deterministic for a seed and thread count. Checkpoints (model, optimizer,
schedule, RNG states) go to --ckpt-dir every --eval-every steps;
--resume continues from the last one. --init starts a new run (fresh optimizer
and schedule) from trained weights, e.g. a continuation on new data.

Example (from the repository root):
    models/python/.venv/bin/python models/python/train.py \\
        --train target/train-data/ngsim-train.npz target/train-data/synth-train \\
        --val target/train-data/ngsim-val.npz target/train-data/synth-val
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

import blind_model as bm
import dataset

MISS_M = 2.0
MOVING_MPS = 2.0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Arrays expected in every .npz: " + ", ".join(dataset.FIELDS))
    p.add_argument("--train", nargs="+", required=True, help=".npz files or directories of them (all used for training)")
    p.add_argument("--val", nargs="+", required=True, help=".npz files or directories; one dataset per file")
    p.add_argument("--repeat", nargs="+", default=[], metavar="FILE=N",
                   help="draw the windows of the --train file FILE (a directory: each of its files) N times per epoch (an integer >= 1), e.g. to "
                        "weigh the real tracks against the synthetic domains; the AR anchors are fit on each window once")
    p.add_argument("--mirror", nargs="+", default=[], metavar="FILE",
                   help="--train files (or directories of them) whose windows are mirrored left to right, each time "
                        "one is drawn with probability 1/2: curvature and the future's lateral coordinate negated, "
                        "left and right indicators swapped (for data without left/right asymmetries of its own, "
                        "e.g. the NGSIM tracks; the synthetic roundabouts turn one way)")
    p.add_argument("--anchor-data", nargs="+", default=None, metavar="NPZ",
                   help="fit the --select anchor anchors on these .npz files or directories instead of the --train "
                        "files, e.g. a continuation on a new synthetic draw that keeps the anchors (and so the modes' "
                        "meaning) of the run it starts from")
    p.add_argument("--steps", type=int, default=6000, help="optimizer steps (default 6000)")
    p.add_argument("--batch", type=int, default=128, help="windows per step (default 128)")
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (default 2e-3)")
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--warmup", type=float, default=0.03, help="linear warm-up share of the steps, then cosine to 1%% of the peak")
    p.add_argument("--select", choices=("free", "teacher", "anchor"), default="free",
                   help="how the AR loss picks each window's best mode: by the ADE of every mode's greedy decode "
                        "(free, default: what the mode predicts at inference), of its teacher-forced soft-expected "
                        "decode (teacher), or of its anchor (anchor: one fixed trajectory per mode, k-means "
                        "centres of the training futures, see class Anchors)")
    p.add_argument("--lateral-weight", type=float, default=1.0,
                   help="weight of the lateral (ego y) error in the AR mode selection (default 1): with --select "
                        "free or teacher in each mode's ADE, where above 1 a mode that gets the lateral path right "
                        "wins over one that gets only the speed right; with --select anchor in the space the anchors "
                        "are fitted and assigned in, where above 1 more of the anchors are lateral manoeuvres")
    p.add_argument("--own-inputs", type=float, default=0.0, metavar="P",
                   help="scheduled sampling: the share of the AR decode's steps (after the first) fed the head's own "
                        "greedy bins of the step before instead of the ground truth's (default 0: teacher forcing)")
    p.add_argument("--anchor-input", action="store_true",
                   help="feed the AR decoder, at every step, its mode's anchor lateral offset (at that step and at 2 s) "
                        "and the lateral offset its fed bins drive to so far (blind_model._Lateral; needs --select "
                        "anchor; from an --init checkpoint without these inputs, their GRU weights start at zero)")
    p.add_argument("--flow-pairs", type=int, default=4, help="(t, noise) pairs per window for the flow loss (default 4)")
    p.add_argument("--flow-weight", type=float, default=1.0)
    p.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--eval-every", type=int, default=250, help="validation + checkpoint every N steps")
    p.add_argument("--val-max", type=int, default=200, help="windows per dataset for intermediate validation")
    p.add_argument("--final-val-max", type=int, default=1000, help="windows per dataset for the final validation")
    p.add_argument("--ckpt-dir", default="target/train-ckpt")
    p.add_argument("--resume", action="store_true", help="continue from CKPT_DIR/last.pt")
    p.add_argument("--init", metavar="WEIGHTS",
                   help="start from these trained weights (a file written by --out) with a fresh optimizer and "
                        "schedule: a continuation run, e.g. on new data or at a lower --lr (a checkpoint found by --resume "
                        "takes precedence, so an interrupted continuation resumes with the same command)")
    p.add_argument("--modes", type=int, default=None, metavar="M",
                   help="the AR head's intent modes (default: the --init checkpoint's, else %d); another count than "
                        "the --init checkpoint's starts the mode classifier and mode embeddings afresh" % bm.MODES)
    p.add_argument("--stop-after", type=int, default=0, metavar="N",
                   help="end after the validation checkpoint of step N (a multiple of --eval-every), "
                        "to --resume with other settings")
    p.add_argument("--out", default="models/training/blind_weights.pt", help="trained weights (for export.py --weights)")
    p.add_argument("--report-dir", default="models/training", help="metrics.json, log.jsonl and curves.png go here")
    args = p.parse_args(argv)
    repeat: dict[str, int] = {}
    for item in args.repeat:
        path, sep, n = item.rpartition("=")
        if not sep or not path or not n.isdigit() or int(n) < 1:
            p.error(f"--repeat {item!r}: expected FILE=N with N a whole number >= 1")
        repeat[os.path.normpath(path)] = int(n)
    args.repeat_counts = repeat
    if args.modes is not None and args.modes < bm.K:
        p.error(f"--modes {args.modes}: the AR head decodes its top {bm.K} modes, so it needs at least {bm.K}")
    if not 0.0 <= args.own_inputs <= 1.0:
        p.error(f"--own-inputs {args.own_inputs}: expected a share in [0, 1]")
    if not (math.isfinite(args.lateral_weight) and args.lateral_weight > 0):
        p.error(f"--lateral-weight {args.lateral_weight}: expected a positive number")
    if args.anchor_data is not None and args.select != "anchor":
        p.error("--anchor-data needs --select anchor")
    if args.anchor_input and args.select != "anchor":
        p.error("--anchor-input needs --select anchor")
    return args


# ---------------------------------------------------------------------------
# Losses
# ---------------------------------------------------------------------------
# What each bin decodes to at inference (`blind.speed_bin_values`: centres, bin 0 = standstill).
SPEED_VALUES = torch.tensor(bm.speed_bin_values(), dtype=torch.float32)
CURV_CENTERS = torch.tensor(bm.curvature_bin_centers(), dtype=torch.float32)
TRAJ_SCALE = torch.tensor(bm.TRAJ_SCALE)


class Anchors:
    """One fixed future trajectory per AR mode, for ``--select anchor``.

    A window's future is compared with constant-speed straight driving from its speed at
    "now": the longitudinal deviation x_t - v0 t and the lateral offset y_t, each divided by
    its standard deviation over the training set, so that a lateral metre is not outweighed
    by the larger longitudinal spread. The anchors are k-means centres (k-means++ seeding,
    fixed seed) of these 2T-vectors; a window's mode is the nearest centre. The greedy
    decodes of the modes start out alike (the lateral paths of a collapsed head agree to the
    centimetre), so selecting on them cannot pull modes apart; fixed anchors assign the lane
    changes, turns and curve entries of each side to their own modes from the first step.
    """

    def __init__(self, centres: torch.Tensor, scale: torch.Tensor) -> None:
        self.centres, self.scale = centres, scale  # [M,2T] normalised, [2]
        self.t = torch.arange(1, bm.STEPS + 1, dtype=torch.float32) * bm.STEP_S

    @staticmethod
    def deviation(v0: torch.Tensor, future: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B] speeds at "now", [B,T,2] futures -> x_t - v0 t and y_t, each [B,T]."""
        t = torch.arange(1, bm.STEPS + 1, dtype=future.dtype) * bm.STEP_S
        return future[..., 0] - v0[:, None].to(future.dtype) * t, future[..., 1]

    @staticmethod
    def fit(w: dataset.Windows, modes: int, seed: int, lateral_weight: float = 1.0, iters: int = 40) -> "Anchors":
        dx, y = Anchors.deviation(w.speed[:, -1].double(), w.future.double())
        # The lateral weight shrinks the lateral unit: a lateral metre counts that many times more.
        scale = torch.stack((dx.std(), y.std() / lateral_weight))
        f = torch.cat((dx / scale[0], y / scale[1]), dim=1)  # [N,2T]
        g = torch.Generator().manual_seed(seed)
        c = f[torch.randint(len(f), (1,), generator=g)]
        for _ in range(modes - 1):  # k-means++ seeding
            d = torch.cdist(f, c).min(dim=1).values ** 2
            c = torch.cat((c, f[torch.multinomial(d / d.sum(), 1, generator=g)]))
        for _ in range(iters):
            a = torch.cdist(f, c).argmin(dim=1)
            for j in range(modes):
                if bool((a == j).any()):
                    c[j] = f[a == j].mean(dim=0)
        return Anchors(c.float(), scale.float())

    def nearest(self, v0: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
        dx, y = Anchors.deviation(v0, future)
        f = torch.cat((dx / self.scale[0], y / self.scale[1]), dim=1)
        return torch.cdist(f, self.centres).argmin(dim=1)

    def trajectories(self, v0: torch.Tensor) -> torch.Tensor:
        """[B] speeds at "now" -> the anchors' waypoints [B,M,T,2]."""
        t = bm.STEPS
        dx = self.centres[:, :t] * self.scale[0]
        y = self.centres[:, t:] * self.scale[1]
        x = v0[:, None, None] * self.t + dx.unsqueeze(0)
        return torch.stack((x, y.unsqueeze(0).expand_as(x)), dim=-1)

    def lateral(self) -> torch.Tensor:
        """The anchors' lateral offsets (m) at the T waypoints, [M,T]."""
        return self.centres[:, bm.STEPS :] * self.scale[1]

    def summary(self) -> list[dict[str, float]]:
        t = bm.STEPS
        return [{"dx_end_m": round(float(c[t - 1] * self.scale[0]), 2), "y_end_m": round(float(c[-1] * self.scale[1]), 2)}
                for c in self.centres]


def losses(enc, ar, flow, b: dataset.Windows, args, gen: torch.Generator,
           anchors: "Anchors | None" = None) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
    tokens = enc(b.speed, b.curvature, b.indicator, b.vehicle_type)
    n = tokens.shape[0]

    # AR head: every mode's reconstruction without gradients picks the best
    # mode, then the best mode is decoded teacher forced with gradients.
    ctx, mode_logits = bm.ar_context(ar, tokens)
    with torch.no_grad():
        all_modes = torch.arange(ar.modes).expand(n, ar.modes)  # free and teacher
        if args.select == "anchor":
            wp = anchors.trajectories(b.speed[:, -1])  # [B,M,T,2]
            diff = wp - b.future.unsqueeze(1)
            err = diff.norm(dim=-1).mean(-1)
            best = anchors.nearest(b.speed[:, -1], b.future)
        elif args.select == "free":
            # What the mode predicts at inference: its greedy decode's bin values.
            sb, cb = bm.ar_greedy_modes(ar, ctx, all_modes)
            v, k = SPEED_VALUES[sb], CURV_CENTERS[cb]  # [B,M,T]
        else:
            s_all, c_all = bm.ar_teacher_forced(ar, ctx, all_modes, b.speed_bin, b.curvature_bin)
            v = torch.softmax(s_all, -1) @ SPEED_VALUES  # [B,M,T] soft-expected speed
            k = torch.softmax(c_all, -1) @ CURV_CENTERS  # soft-expected curvature
            del s_all, c_all
        if args.select != "anchor":
            wp = bm.integrate_arcs(v, k)  # [B,M,T,2]
            diff = wp - b.future.unsqueeze(1)  # [B,M,T,2], ego frame: x ahead, y to the left
            err = diff.norm(dim=-1).mean(-1)  # [B,M] ADE
            if args.lateral_weight != 1.0:
                w = torch.tensor([1.0, args.lateral_weight])
                best = (diff * w).norm(dim=-1).mean(-1).argmin(dim=1)  # [B]
            else:
                best = err.argmin(dim=1)  # [B]
    rows = torch.arange(n)
    if args.own_inputs > 0:
        s_sel, c_sel = bm.ar_own_inputs(ar, ctx, best.unsqueeze(1), b.speed_bin, b.curvature_bin, args.own_inputs, gen)
    else:
        s_sel, c_sel = bm.ar_teacher_forced(ar, ctx, best.unsqueeze(1), b.speed_bin, b.curvature_bin)
    speed_ce = F.cross_entropy(s_sel.reshape(-1, bm.N_SPEED_BINS), b.speed_bin.reshape(-1))
    curv_ce = F.cross_entropy(c_sel.reshape(-1, bm.N_CURV_BINS), b.curvature_bin.reshape(-1))
    mode_ce = F.cross_entropy(mode_logits, best)
    ar_loss = speed_ce + curv_ce + mode_ce

    # Flow head, rectified flow.
    p = args.flow_pairs
    x1 = (b.future / TRAJ_SCALE).unsqueeze(1).expand(n, p, bm.STEPS, 2)
    x0 = torch.randn(n, p, bm.STEPS, 2, generator=gen)
    t = torch.rand(n, p, generator=gen)
    x_t = (1.0 - t)[..., None, None] * x0 + t[..., None, None] * x1
    vel = bm.flow_velocity_batched(flow, bm.flow_memory(flow, tokens), x_t, t)
    flow_mse = F.mse_loss(vel, x1 - x0)

    total = ar_loss + args.flow_weight * flow_mse
    stats = {
        "loss": float(total.detach()),
        "speed_ce": float(speed_ce.detach()),
        "curv_ce": float(curv_ce.detach()),
        "mode_ce": float(mode_ce.detach()),
        "flow_mse": float(flow_mse.detach()),
        "best_mode_ade": float(err[rows, best].mean()),
    }
    return total, stats, best


# ---------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------
def ctrv(w: dataset.Windows) -> torch.Tensor:
    v = w.speed[:, -1:].expand(-1, bm.STEPS).double()
    k = w.curvature[:, -1:].expand(-1, bm.STEPS).double()
    return bm.integrate_arcs(v, k).float().unsqueeze(1)  # [B,1,T,2]


def displacement(cands: torch.Tensor, future: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """cands [B,K,T,2] ranked -> per-candidate ADE and FDE [B,K]."""
    d = (cands - future.unsqueeze(1)).norm(dim=-1)
    return d.mean(-1), d[..., -1]


def topk_metrics(ade: torch.Tensor, fde: torch.Tensor, k: int) -> dict[str, float]:
    a, f = ade[:, :k].min(1).values, fde[:, :k].min(1).values
    return {"ade": float(a.mean()), "fde": float(f.mean()), "mr": float((f > MISS_M).float().mean() * 100.0)}


@torch.no_grad()
def predict(enc, ar, flow, w: dataset.Windows, seed: int, chunk: int = 500) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, list[torch.Tensor]] = {"ar": [], "flow": [], "ctrv": []}
    for i in range(0, len(w), chunk):
        c = w.take(torch.arange(i, min(i + chunk, len(w))))
        tokens = enc(c.speed, c.curvature, c.indicator, c.vehicle_type)
        _, sb, cb = bm.ar_greedy_batched(ar, tokens)
        out["ar"].append(bm.integrate_arcs(SPEED_VALUES.double()[sb], CURV_CENTERS.double()[cb]).float())
        x0 = torch.randn(len(c), bm.K, bm.STEPS, 2, generator=gen)
        x0[:, 0] = 0.0
        out["flow"].append(bm.flow_sample_batched(flow, tokens, x0))
        out["ctrv"].append(ctrv(c))
    return {k: torch.cat(v) for k, v in out.items()}


def evaluate(enc, ar, flow, vals: list[dataset.Windows], seed: int) -> dict[str, dict]:
    enc.eval(), ar.eval(), flow.eval()
    res: dict[str, dict] = {}
    for w in vals:
        pred = predict(enc, ar, flow, w, seed)
        moving = w.speed[:, -1] >= MOVING_MPS
        entry: dict[str, dict] = {"n": len(w), "n_moving": int(moving.sum())}
        for subset, mask in (("all", torch.ones(len(w), dtype=torch.bool)), ("moving", moving)):
            if not bool(mask.any()):
                continue
            m: dict[str, dict] = {}
            for method, cands in pred.items():
                ade, fde = displacement(cands[mask], w.future[mask])
                m[method] = {f"k{k}": topk_metrics(ade, fde, k) for k in ((1,) if method == "ctrv" else (1, 10))}
            entry[subset] = m
        res[w.name] = entry
    enc.train(), ar.train(), flow.train()
    return res


def summary_line(res: dict[str, dict]) -> str:
    parts = []
    for name, e in res.items():
        m = e["all"]
        parts.append(
            f"{name}: CTRV@1 {m['ctrv']['k1']['fde']:.2f} | AR@1 {m['ar']['k1']['fde']:.2f} @10 {m['ar']['k10']['fde']:.2f}"
            f" MR {m['ar']['k10']['mr']:.1f}% | flow@1 {m['flow']['k1']['fde']:.2f} @10 {m['flow']['k10']['fde']:.2f}"
            f" MR {m['flow']['k10']['mr']:.1f}%"
        )
    return "\n      ".join(parts)


def subsample(w: dataset.Windows, n: int, seed: int) -> dataset.Windows:
    if len(w) <= n:
        return w
    g = torch.Generator().manual_seed(seed)
    idx = torch.sort(torch.randperm(len(w), generator=g)[:n]).values
    return w.take(idx)


# ---------------------------------------------------------------------------
# Curves
# ---------------------------------------------------------------------------
def plot_curves(log: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [r for r in log if r["kind"] == "train"]
    val = [r for r in log if r["kind"] == "val"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    steps = [r["step"] for r in train]
    ax = axes[0]
    for key, label in (("speed_ce", "AR speed CE"), ("curv_ce", "AR curvature CE"), ("mode_ce", "AR mode CE")):
        ax.plot(steps, [r[key] for r in train], label=label)
    ax.set_xlabel("step"), ax.set_ylabel("cross-entropy (nats)"), ax.set_title("AR head (train)")
    ax.legend(), ax.grid(alpha=0.3)
    ax = axes[1]
    ax.plot(steps, [r["flow_mse"] for r in train], label="flow MSE", color="C3")
    ax.set_yscale("log"), ax.set_xlabel("step"), ax.set_title("flow head (train)")
    ax.legend(), ax.grid(alpha=0.3, which="both")
    ax = axes[2]
    if val:
        names = list(val[0]["metrics"].keys())
        vs = [r["step"] for r in val]
        for i, name in enumerate(names):
            col = f"C{i}"
            ax.plot(vs, [r["metrics"][name]["all"]["ar"]["k10"]["fde"] for r in val], "-o", ms=3, color=col, label=f"{name} AR minFDE@10")
            ax.plot(vs, [r["metrics"][name]["all"]["flow"]["k10"]["fde"] for r in val], "--s", ms=3, color=col, label=f"{name} flow minFDE@10")
            ax.axhline(val[0]["metrics"][name]["all"]["ctrv"]["k1"]["fde"], color=col, ls=":", lw=1, label=f"{name} CTRV FDE@1")
        ax.set_yscale("log")
        ax.legend(fontsize=6)
    ax.set_xlabel("step"), ax.set_ylabel("m"), ax.set_title("validation"), ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------
# Main loop
# ---------------------------------------------------------------------------
def lr_factor(step: int, total: int, warmup: float) -> float:
    w = max(1, int(total * warmup))
    if step < w:
        return (step + 1) / w
    p = (step - w) / max(1, total - w)
    return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * p))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    t_start = time.time()

    train_files = dataset.expand_paths(args.train)
    val_files = dataset.expand_paths(args.val)
    parts = [dataset.load(f) for f in train_files]
    vals_full = [dataset.load(f) for f in val_files]
    names = [w.name for w in vals_full]
    if len(set(names)) != len(names):  # make validation dataset names unique
        for i, w in enumerate(vals_full):
            w.name = os.path.splitext(os.path.basename(val_files[i]))[0]
    counts = {os.path.normpath(f): n for key, n in args.repeat_counts.items() for f in dataset.expand_paths([key])}
    unknown = sorted(set(counts) - {os.path.normpath(f) for f in train_files})
    if unknown:
        raise SystemExit(f"--repeat names files that are not --train files: {', '.join(unknown)}")
    reps = [counts.get(os.path.normpath(f), 1) for f in train_files]
    mirror_files = {os.path.normpath(f) for f in dataset.expand_paths(args.mirror)}
    unknown = sorted(mirror_files - {os.path.normpath(f) for f in train_files})
    if unknown:
        raise SystemExit(f"--mirror names files that are not --train files: {', '.join(unknown)}")
    once = dataset.concat(parts, "train")
    train = dataset.concat([p for p, r in zip(parts, reps) for _ in range(r)], "train") if max(reps) > 1 else once
    mirrored = [os.path.normpath(f) in mirror_files for f in train_files]
    mirrorable = torch.cat([torch.full((len(p),), m) for p, r, m in zip(parts, reps, mirrored) for _ in range(r)])
    print("train:", ", ".join(f"{p.name} {len(p)}" + (f" x{r}" if r > 1 else "") + (" (mirrored at random)" if m else "")
                              for p, r, m in zip(parts, reps, mirrored)),
          f"= {len(train)} windows per epoch")
    print("val:  ", ", ".join(f"{w.name} {len(w)}" for w in vals_full))
    vals_small = [subsample(w, args.val_max, args.seed + 1) for w in vals_full]
    models = bm.build_models(args.seed, args.init, args.modes, args.anchor_input or None)
    modes = models["ar_head"].modes  # --modes, else the --init checkpoint's, else bm.MODES
    anchors = None
    if args.select == "anchor":
        fit_on = once if args.anchor_data is None else dataset.concat(
            [dataset.load(f) for f in dataset.expand_paths(args.anchor_data)], "anchor-data")
        anchors = Anchors.fit(fit_on, modes, args.seed, args.lateral_weight)
    if models["ar_head"].anchor_input:
        if anchors is None:
            raise SystemExit("error: the AR head has anchor inputs (its --init checkpoint does), which need --select anchor")
        with torch.no_grad():
            models["ar_head"].anchor_y.copy_(anchors.lateral() / bm.TRAJ_SCALE[1])
    if anchors is not None:
        print("anchors (deviation from constant speed, lateral offset at 2 s, m):",
              ", ".join(f"({a['dx_end_m']:+.1f}, {a['y_end_m']:+.1f})" for a in anchors.summary()))

    enc, ar, flow = models["encoder"].train(), models["ar_head"].train(), models["flow_head"].train()
    params = [p for m in (enc, ar, flow) for p in m.parameters()]
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": args.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=args.lr, betas=(0.9, 0.99))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, args.steps, args.warmup))
    data_gen = torch.Generator().manual_seed(args.seed + 100)
    noise_gen = torch.Generator().manual_seed(args.seed + 200)
    os.makedirs(args.ckpt_dir, exist_ok=True)
    last = os.path.join(args.ckpt_dir, "last.pt")
    log: list[dict] = []
    step, perm, pos, elapsed0 = 0, torch.randperm(len(train), generator=data_gen), 0, 0.0
    if args.resume and os.path.exists(last):
        ck = torch.load(last, map_location="cpu", weights_only=False)
        enc.load_state_dict(ck["encoder"]), ar.load_state_dict(ck["ar_head"]), flow.load_state_dict(ck["flow_head"])
        opt.load_state_dict(ck["opt"]), sched.load_state_dict(ck["sched"])
        data_gen.set_state(ck["data_gen"]), noise_gen.set_state(ck["noise_gen"])
        step, perm, pos, log, elapsed0 = ck["step"], ck["perm"], ck["pos"], ck["log"], ck["elapsed"]
        print(f"resumed at step {step}")

    def save_ckpt() -> None:
        tmp = last + ".tmp"
        torch.save({"encoder": enc.state_dict(), "ar_head": ar.state_dict(), "flow_head": flow.state_dict(),
                    "opt": opt.state_dict(), "sched": sched.state_dict(), "data_gen": data_gen.get_state(),
                    "noise_gen": noise_gen.get_state(), "step": step, "perm": perm, "pos": pos, "log": log,
                    "elapsed": elapsed0 + time.time() - t_start, "args": vars(args)}, tmp)
        os.replace(tmp, last)

    acc: dict[str, float] = {}
    mode_hist = torch.zeros(modes, dtype=torch.long)
    n_acc, t_last = 0, time.time()
    while step < args.steps:
        if pos + args.batch > len(train):
            perm, pos = torch.randperm(len(train), generator=data_gen), 0
        idx = perm[pos : pos + args.batch]
        b = train.take(idx)
        if mirror_files:
            b = b.mirror(mirrorable[idx] & (torch.rand(len(idx), generator=data_gen) < 0.5))
        pos += args.batch
        loss, stats, best = losses(enc, ar, flow, b, args, noise_gen, anchors)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, args.clip)
        opt.step()
        sched.step()
        step += 1
        for k, v in stats.items():
            acc[k] = acc.get(k, 0.0) + v
        acc["gnorm"] = acc.get("gnorm", 0.0) + float(gnorm)
        mode_hist += torch.bincount(best, minlength=modes)
        n_acc += 1
        if step % 50 == 0 or step == args.steps:
            rec = {"kind": "train", "step": step, "lr": sched.get_last_lr()[0], **{k: v / n_acc for k, v in acc.items()}}
            used = int((mode_hist > 0).sum())
            top = mode_hist.float().max() / mode_hist.sum()
            rec["modes_used"], rec["top_mode_share"] = used, float(top)
            log.append(rec)
            rate = n_acc * args.batch / (time.time() - t_last)
            el = elapsed0 + time.time() - t_start
            print(f"step {step:5d}/{args.steps} lr {rec['lr']:.2e} loss {rec['loss']:.3f} speed {rec['speed_ce']:.3f} "
                  f"curv {rec['curv_ce']:.3f} mode {rec['mode_ce']:.3f} flow {rec['flow_mse']:.4f} "
                  f"bestADE {rec['best_mode_ade']:.2f} m, modes {used} (top {top:.2f}) | {rate:.0f} win/s, {el / 60:.1f} min",
                  flush=True)
            acc, n_acc, t_last = {}, 0, time.time()
            mode_hist.zero_()
        if step % args.eval_every == 0 and step < args.steps:
            res = evaluate(enc, ar, flow, vals_small, args.seed + 2)
            log.append({"kind": "val", "step": step, "metrics": res})
            print(f"  val @ {step}: " + summary_line(res), flush=True)
            save_ckpt()
            if args.stop_after and step >= args.stop_after:
                print(f"stopped after the checkpoint of step {step} (--stop-after); continue with --resume", flush=True)
                return 0
            t_last = time.time()

    save_ckpt()
    print("final validation ...", flush=True)
    vals_final = [subsample(w, args.final_val_max, args.seed + 1) for w in vals_full]
    res = evaluate(enc, ar, flow, vals_final, args.seed + 2)
    log.append({"kind": "val", "step": step, "metrics": res})
    print("  final: " + summary_line(res))
    wall = elapsed0 + time.time() - t_start

    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    torch.save({"encoder": enc.state_dict(), "ar_head": ar.state_dict(), "flow_head": flow.state_dict()}, args.out)
    os.makedirs(args.report_dir, exist_ok=True)
    final_train = [r for r in log if r["kind"] == "train"][-1]
    report = {
        "train": {p.name: len(p) for p in parts},
        "train_files": [os.path.relpath(f) for f in train_files],
        "val": {w.name: len(w) for w in vals_full},
        "val_files": [os.path.relpath(f) for f in val_files],
        "args": {k: v for k, v in vars(args).items()},
        "wall_s": round(wall, 1),
        "anchors": anchors.summary() if anchors is not None else None,
        "final_train": final_train,
        "final_val": res,
    }
    with open(os.path.join(args.report_dir, "metrics.json"), "w") as f:
        json.dump(report, f, indent=1, sort_keys=True)
    with open(os.path.join(args.report_dir, "log.jsonl"), "w") as f:
        for r in log:
            f.write(json.dumps(r, sort_keys=True) + "\n")
    plot_curves(log, os.path.join(args.report_dir, "curves.png"))
    print(f"wrote {args.out}, {args.report_dir}/{{metrics.json,log.jsonl,curves.png}}; wall {wall / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
