"""Compares Euler time grids for the flow head's sampler on evaluation windows.

For each dataset and each schedule ("uniform" or "power:P", see euler.py and the ONNX metadata
key blind.euler_schedule) this runs the sampler with onnxruntime on the ONNX graphs (candidate
0 from a zero base, the others from NumPy Gaussian bases, the same bases for every schedule)
and prints FDE of candidate 0, minFDE and miss rate (no final point within 2 m) over the K
candidates, and their spread (mean distance of the final points to their centroid). The
number of velocity evaluations is the model's blind.euler_steps for every schedule unless
--steps overrides it; --solvers midpoint runs the second-order midpoint rule on the same
number of evaluations instead (not what the compiler generates). Use it to choose
blind.euler_schedule for a new checkpoint; keep the sets you report on out of the choice.

    models/python/.venv/bin/python models/python/flow_grid.py --data data/eval/synth-urban.npz \\
        --schedules uniform,power:2,power:3
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import onnxruntime as ort

import euler


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True,
                   help=".npz windows (as `blind data` writes them: speed, curvature, indicator, vehicle_type, future)")
    p.add_argument("--models", default="models/blind", help="folder with encoder.onnx and flow_head.onnx")
    p.add_argument("--schedules", default="uniform,power:2", help="comma-separated schedules")
    p.add_argument("--steps", type=int, default=None,
                   help="velocity evaluations per sample (default: the model's Euler steps)")
    p.add_argument("--solvers", default="euler",
                   help="comma-separated: euler (the compiler's sampler), midpoint (second order, "
                        "half as many intervals of the schedule, two evaluations each)")
    p.add_argument("--windows", type=int, default=250, help="windows per dataset (a seeded random subset)")
    p.add_argument("--seed", type=int, default=0, help="seed of the subset and the Gaussian bases")
    args = p.parse_args(argv)

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    enc = ort.InferenceSession(os.path.join(args.models, "encoder.onnx"), so)
    flow = ort.InferenceSession(os.path.join(args.models, "flow_head.onnx"), so)
    meta = flow.get_modelmeta().custom_metadata_map
    k, steps = int(meta["blind.k"]), int(meta["blind.steps"])
    scale = np.array(json.loads(meta["blind.traj_scale"]), np.float32)
    n_steps = args.steps or int(meta["blind.euler_steps"])
    schedules = [s.strip() for s in args.schedules.split(",") if s.strip()]
    for s in schedules:
        try:
            euler.euler_grid(n_steps, s)
        except ValueError:
            sys.exit(f"flow_grid.py: schedule '{s}': expected 'uniform' or 'power:P' with 0 < P <= 16")
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    bad = [s for s in solvers if s not in ("euler", "midpoint")]
    if bad:
        sys.exit(f"flow_grid.py: solver '{bad[0]}': expected euler or midpoint")
    if "midpoint" in solvers and n_steps % 2:
        sys.exit(f"flow_grid.py: midpoint needs an even --steps (two evaluations per interval), got {n_steps}")
    print(f"model grid: {meta.get('blind.euler_schedule', 'uniform')}, {n_steps} velocity evaluations, K = {k}")
    print(f"{'dataset':24s} {'solver':8s} {'schedule':10s} {'windows':>7s} {'FDE@1':>7s} {'minFDE@K':>9s} {'MR@K':>6s} {'spread':>7s}")
    for path in args.data:
        try:
            z = np.load(path)
        except (OSError, ValueError) as e:
            sys.exit(f"flow_grid.py: {path}: {e}")
        missing = [key for key in ("speed", "curvature", "indicator", "vehicle_type", "future") if key not in z]
        if missing:
            sys.exit(f"flow_grid.py: {path}: no array {', '.join(missing)} (write windows with `blind data`)")
        rng = np.random.default_rng(args.seed)
        idx = rng.permutation(len(z["speed"]))[: args.windows]
        bases = rng.standard_normal((len(idx), k, steps, 2)).astype(np.float32)
        bases[:, 0] = 0.0
        tokens = [
            enc.run(None, {
                "speed": z["speed"][i : i + 1],
                "curvature": z["curvature"][i : i + 1],
                "indicator": z["indicator"][i : i + 1].astype(np.int64),
                "vehicle_type": z["vehicle_type"][i : i + 1].astype(np.int64),
            })[0]
            for i in idx
        ]
        for solver, s in [(solver, s) for solver in solvers for s in schedules]:
            if solver == "midpoint":
                def run(tok, base, s=s):
                    return euler.sample_ort_midpoint(flow, tok, base, n_steps, s)
            else:
                grid = euler.model_grid({"blind.euler_schedule": s}, n_steps)

                def run(tok, base, grid=grid):
                    return euler.sample_ort(flow, tok, base, grid)
            fde1, fde, spread = [], [], []
            for w, i in enumerate(idx):
                x = run(tokens[w], bases[w])
                end = (x * scale)[:, -1]
                d = np.linalg.norm(end - z["future"][i, -1], axis=-1)
                fde1.append(d[0])
                fde.append(d.min())
                spread.append(np.linalg.norm(end - end.mean(0), axis=-1).mean())
            fde = np.array(fde)
            print(f"{os.path.basename(path):24s} {solver:8s} {s:10s} {len(idx):7d} {np.mean(fde1):7.3f} "
                  f"{fde.mean():9.3f} {100 * np.mean(fde > 2.0):5.1f}% {np.mean(spread):7.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
