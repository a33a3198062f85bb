"""How far sideways the flow candidates reach on the AEB set's lane changes and curves.

The false triggers the flow head leaves on the FP set (docs/aeb.md) are mostly lane changes
and curve entries where every candidate stays too close to the straight path. This prints,
per kind, the mean lateral offset of the driver's true position at 2 s, the mean offset of the
candidate furthest that way, and the share of samples on which no candidate gets 70 % of the
way. It runs the ONNX graphs with onnxruntime and draws the Gaussian bases with NumPy
(candidate 0 from a zero base, as the predictor does), so its draws are not the predictor's.

    models/python/.venv/bin/python models/python/aeb_reach.py [--sets data/aeb] [--models models/blind]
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
    p.add_argument("--models", default="models/blind", help="folder with encoder.onnx and flow_head.onnx")
    p.add_argument("--seed", type=int, default=0, help="seed of the NumPy Gaussian bases")
    args = p.parse_args(argv)

    fp_path = os.path.join(args.sets, "fp.npz")
    if not os.path.exists(fp_path):
        sys.exit(f"aeb_reach.py: {fp_path} not found (write it with `blind aeb generate`)")
    z = np.load(fp_path)
    enc = ort.InferenceSession(os.path.join(args.models, "encoder.onnx"))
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
            tokens = enc.run(None, {
                "speed": z["speed"][i : i + 1],
                "curvature": z["curvature"][i : i + 1],
                "indicator": z["indicator"][i : i + 1].astype(np.int64),
                "vehicle_type": z["vehicle_type"][i : i + 1].astype(np.int64),
            })[0]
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


if __name__ == "__main__":
    sys.exit(main())
