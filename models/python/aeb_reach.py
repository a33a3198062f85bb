"""How far sideways the candidates reach on the AEB set's lane changes and curves.

The false triggers the heads leave on the FP set (docs/aeb.md) are mostly lane changes and
curve entries where every candidate stays too close to the straight path. This prints, per
kind, the mean lateral offset of the driver's true position at 2 s, the mean offset of the
candidate furthest that way, and the share of samples on which no candidate gets 70 % of the
way. It runs the ONNX graphs with onnxruntime.

--head flow (default) draws the Gaussian bases with NumPy (candidate 0 from a zero base, as
the predictor does), so its draws are not the predictor's; it needs only onnxruntime and
NumPy. --head ar takes the AR head's top-k decodes (bin values integrated as the predictor
does, by blind_model's integrator, so it needs torch as well); with --weights (a train.py
checkpoint) it also decodes every one of the M modes (by the curvature rule of --curvature-decode,
default the shipped graphs') and prints each
mode's mean lateral offset at 2 s next to its anchor's (the checkpoint's metrics.json beside
it, `anchors`), and how often a mode outside the top k would have got 70 % of the way. With
--windows (dataset .npz files, e.g. held-out training windows) and --anchor-data (the files
the anchors were fitted on, as for train.py) it prints, per lateral anchor, the windows whose
future is nearest that anchor: the driver's mean lateral offset at 2 s and that mode's decode.

    models/python/.venv/bin/python models/python/aeb_reach.py [--sets data/aeb] [--models models/blind]
        [--head flow|ar] [--weights models/training/blind_weights.pt
        [--windows NPZ... --anchor-data NPZ...]]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import onnxruntime as ort

import euler

KINDS = {11: "lane-change", 13: "curve-roadside"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", default="data/aeb", help="folder with fp.npz (default data/aeb)")
    p.add_argument("--models", default="models/blind", help="folder with encoder.onnx and flow_head.onnx (--head ar: ar_head.onnx)")
    p.add_argument("--seed", type=int, default=0, help="seed of the NumPy Gaussian bases")
    p.add_argument("--head", choices=("flow", "ar"), default="flow", help="which head's candidates (default flow; ar needs torch)")
    p.add_argument("--weights", default=None,
                   help="--head ar: also decode every mode of this train.py checkpoint")
    p.add_argument("--curvature-decode", default=None, metavar="RULE",
                   help="--weights: decode the modes with this curvature rule (argmax or expected; default "
                        "blind_model.CURVATURE_DECODE, the shipped graphs' rule)")
    p.add_argument("--windows", nargs="+", default=None, metavar="NPZ",
                   help="--weights: each lateral mode's decode on these windows' futures nearest its anchor")
    p.add_argument("--anchor-data", nargs="+", default=None, metavar="NPZ",
                   help="--windows: the files the checkpoint's anchors were fitted on (train.py --anchor-data)")
    args = p.parse_args(argv)
    if args.weights is not None and args.head != "ar":
        p.error("--weights goes with --head ar")
    if args.curvature_decode is not None and args.weights is None:
        p.error("--curvature-decode goes with --weights")
    if (args.windows is None) != (args.anchor_data is None) or (args.windows is not None and args.weights is None):
        p.error("--windows and --anchor-data go together, with --weights")

    fp_path = os.path.join(args.sets, "fp.npz")
    if not os.path.exists(fp_path):
        sys.exit(f"aeb_reach.py: {fp_path} not found (write it with `blind aeb generate`)")
    z = np.load(fp_path)
    enc = ort.InferenceSession(os.path.join(args.models, "encoder.onnx"))
    if args.head == "ar":
        models = None
        if args.weights is not None:
            import blind_model as bm

            try:
                models = bm.build_models(0, args.weights, curvature_decode=args.curvature_decode or bm.CURVATURE_DECODE)
            except ValueError as e:
                sys.exit(f"aeb_reach.py: --curvature-decode: {e}")
        ar_reach(z, enc, ort.InferenceSession(os.path.join(args.models, "ar_head.onnx")), models, args.weights)
        if args.windows is not None:
            decode_on_windows(models, args.windows, args.anchor_data)
        return 0
    flow = ort.InferenceSession(os.path.join(args.models, "flow_head.onnx"))
    rng = np.random.default_rng(args.seed)
    # The sampler's contract from the flow head's metadata (models/README.md).
    meta = flow.get_modelmeta().custom_metadata_map
    k, steps = int(meta["blind.k"]), int(meta["blind.steps"])
    traj_scale = json.loads(meta["blind.traj_scale"])
    grid = euler.model_grid(meta)
    for code, name in KINDS.items():
        idx = np.where(z["kind"] == code)[0]
        if len(idx) == 0:
            continue
        true_y, reach = [], []
        for i in idx:
            tokens = encode(enc, z, i)
            x = rng.standard_normal((k, steps, 2)).astype(np.float32)
            x[0] = 0.0
            x = euler.sample_ort(flow, tokens, x, grid)
            y_end = x[:, -1, 1] * traj_scale[1]
            ty = float(z["future"][i, -1, 1])
            side = 1.0 if ty >= 0 else -1.0
            true_y.append(abs(ty))
            reach.append(float((side * y_end).max()))
        true_y, reach = np.array(true_y), np.array(reach)
        short = np.mean(reach < 0.7 * true_y) * 100
        print(f"{name}: {len(idx)} samples; true lateral offset at 2 s {true_y.mean():.2f} m, "
              f"furthest candidate that way {reach.mean():.2f} m; no candidate at 70 % of it on {short:.0f} %")
    return 0


def encode(enc: ort.InferenceSession, z, i: int) -> np.ndarray:
    return enc.run(None, {
        "speed": z["speed"][i : i + 1],
        "curvature": z["curvature"][i : i + 1],
        "indicator": z["indicator"][i : i + 1].astype(np.int64),
        "vehicle_type": z["vehicle_type"][i : i + 1].astype(np.int64),
    })[0]


def lateral_end(speed_bin, curvature_bin):
    """The lateral offset at 2 s of AR bin decodes [..., T] (bin values integrated as the
    predictor does), a tensor [...]."""
    import blind_model as bm
    from train import CURV_CENTERS, SPEED_VALUES

    return bm.integrate_arcs(SPEED_VALUES[speed_bin], CURV_CENTERS[curvature_bin])[..., -1, 1]


def ar_reach(z, enc: ort.InferenceSession, ar: ort.InferenceSession, models, weights: str | None) -> None:
    import torch

    for code, name in KINDS.items():
        idx = np.where(z["kind"] == code)[0]
        if len(idx) == 0:
            continue
        true_y, reach, tokens = [], [], []
        for i in idx:
            tok = encode(enc, z, i)
            _, sb, cb = ar.run(None, {"tokens": tok})
            y_end = lateral_end(torch.from_numpy(sb[0]), torch.from_numpy(cb[0])).numpy()
            ty = float(z["future"][i, -1, 1])
            side = 1.0 if ty >= 0 else -1.0
            true_y.append(abs(ty))
            reach.append(float((side * y_end).max()))
            tokens.append(tok[0])
        true_y, reach = np.array(true_y), np.array(reach)
        short = np.mean(reach < 0.7 * true_y) * 100
        print(f"{name}: {len(idx)} samples; true lateral offset at 2 s {true_y.mean():.2f} m, "
              f"furthest top-{sb.shape[1]} AR candidate that way {reach.mean():.2f} m; "
              f"no candidate at 70 % of it on {short:.0f} %")
        if models is not None:
            all_modes(models, np.stack(tokens), z["future"][idx, -1, 1], weights, sb.shape[1])


def all_modes(models, tokens: np.ndarray, true_y: np.ndarray, weights: str, k: int) -> None:
    """Every mode's greedy decode on these samples against its anchor, and whether a mode
    outside the top k gets 70 % of the way where none inside does."""
    import torch

    import blind_model as bm

    ar = models["ar_head"]
    with torch.no_grad():
        ctx, logits = bm.ar_context(ar, torch.from_numpy(tokens))
        modes = torch.arange(ar.modes).expand(len(tokens), ar.modes)
        sb, cb = bm.ar_greedy_modes(ar, ctx, modes)
        y_end = lateral_end(sb, cb).numpy()  # [B,M]
    rank = np.argsort(np.argsort(-logits.numpy(), axis=1), axis=1)
    side = np.where(true_y >= 0, 1.0, -1.0)[:, None]
    ok = side * y_end >= 0.7 * np.abs(true_y)[:, None]
    inside = (ok & (rank < k)).any(1)
    outside = (ok & (rank >= k)).any(1) & ~inside
    print(f"  all {ar.modes} modes: one at 70 % of the way on {ok.any(1).mean() * 100:.0f} % of the samples, "
          f"in the top {k} on {inside.mean() * 100:.0f} %, only outside it on {outside.mean() * 100:.0f} %")
    metrics = os.path.join(os.path.dirname(weights), "metrics.json")
    anchors = json.load(open(metrics)).get("anchors") if os.path.exists(metrics) else None
    for m in range(ar.modes):
        a = f"anchor {anchors[m]['y_end_m']:+.2f} m, " if anchors and len(anchors) == ar.modes else ""
        print(f"    mode {m:2d}: {a}decoded {y_end[:, m].mean():+.2f} m (mean lateral offset at 2 s)")


def decode_on_windows(models, windows: list[str], anchor_data: list[str], most: int = 3000) -> None:
    """Per lateral anchor (more than 0.5 m to the side at 2 s): on the windows (at most `most`
    per file, a fixed random subset) whose future is nearest it, the driver's mean lateral
    offset at 2 s and the greedy decode of that mode."""
    import torch

    import blind_model as bm
    import dataset
    from train import Anchors

    enc, ar = models["encoder"], models["ar_head"]
    fit_on = dataset.concat([dataset.load(f) for f in dataset.expand_paths(anchor_data)], "anchor-data")
    anchors = Anchors.fit(fit_on, ar.modes, 0)
    ends = anchors.summary()
    for f in dataset.expand_paths(windows):
        w = dataset.load(f)
        n = min(len(w), most)
        w = w.take(torch.randperm(len(w), generator=torch.Generator().manual_seed(0))[:n])
        with torch.no_grad():
            ctx, _ = bm.ar_context(ar, enc(w.speed, w.curvature, w.indicator, w.vehicle_type))
            nearest = anchors.nearest(w.speed[:, -1], w.future)
            sb, cb = bm.ar_greedy_modes(ar, ctx, nearest[:, None])
            y_dec = lateral_end(sb, cb)[:, 0]
        print(f"{f}: {n} windows; per lateral anchor: windows nearest it, the driver's and the mode's "
              "mean lateral offset at 2 s")
        for j, e in enumerate(ends):
            sel = nearest == j
            if abs(e["y_end_m"]) > 0.5 and int(sel.sum()) > 0:
                print(f"  mode {j:2d}: anchor {e['y_end_m']:+.2f} m, {int(sel.sum()):4d} windows, "
                      f"driver {float(w.future[sel, -1, 1].mean()):+.2f} m, decode {float(y_dec[sel].mean()):+.2f} m")


if __name__ == "__main__":
    sys.exit(main())
