"""Golden test sets for the exported graphs, computed by onnxruntime.

For every exported X.onnx this writes X/test_data_set_N/input_K.pb and
output_K.pb (serialized TensorProto named after the graph's inputs/outputs),
N = 0..N_SETS-1. Outputs come from onnxruntime (CPUExecutionProvider, one
thread); the PyTorch module is run on the same inputs and the max abs error is
printed (int64 outputs must be identical).

Inputs are realistic and deterministic (numpy PCG64, fixed seeds):
  * history: speeds 0-35 m/s (start speed + small acceleration + jitter),
    curvature within +-0.2 1/m (mostly near zero), indicator held over a
    stretch (turning histories signal their side), vehicle type = N mod 4 so the
    sets cover car, van, truck and bus;
  * tokens (ar_head, flow_head) = onnxruntime output of models/blind/encoder.onnx
    on set N's history;
  * flow: t ~ U[0,1] per candidate, x_t = (1-t) x0 + t x1 with x0 ~ N(0,1) and
    x1 a constant-speed/curvature rollout of the history scaled by TRAJ_SCALE;
    set 0 candidate 0 is the sampler's deterministic start (x_t = 0, t = 0).
Histories whose AR decode has a near tie (a top-k rank or an argmax decided
by less than MIN_LOGIT_GAP / MIN_PROB_GAP in PyTorch, or an expected curvature
within MIN_CURV_GAP of a tie between two bins) are skipped, so every correct
implementation must reproduce the integer outputs.

Normally run through export.py; standalone (goldens only, files must exist):
    models/python/.venv/bin/python models/python/make_goldens.py [--weights CKPT | --weights random]
"""

from __future__ import annotations

import math
import os
import shutil
import sys

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper

import blind_model as bm

N_SETS = 4
HISTORY_SEED = 20240
FLOW_SEED = 20241
MIN_LOGIT_GAP = 1e-3
MIN_PROB_GAP = 1e-4
MIN_CURV_GAP = 1e-6  # 1/m: the "expected" curvature rule's distance from a tie (blind_model.curvature_margin)


def session(path: str) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def history(rng: np.random.Generator, vehicle_type: int) -> dict[str, np.ndarray]:
    n = bm.HISTORY_LEN
    t = np.arange(n) * bm.HISTORY_DT_S
    v0 = rng.uniform(0.0, 35.0)
    accel = float(np.clip(rng.normal(0.0, 1.2), -4.0, 3.0))
    speed = v0 + accel * (t - t[-1]) + np.cumsum(rng.normal(0.0, 0.05, n))
    speed = np.clip(speed, 0.0, 35.0)

    regime = rng.choice(3, p=[0.5, 0.35, 0.15])  # straight, gentle, turning
    if regime == 0:
        base = rng.normal(0.0, 0.002)
    elif regime == 1:
        base = rng.normal(0.0, 0.02)
    else:
        base = rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.18)
    rate = rng.normal(0.0, 0.02)  # 1/m per second
    curv = base + rate * (t - t[-1]) + np.cumsum(rng.normal(0.0, 0.0005, n))
    curv = np.clip(curv, -0.2, 0.2)

    if regime == 2:
        code = 1 if base > 0 else 2  # left turn (positive curvature) -> left indicator
    else:
        code = int(rng.choice(3, p=[0.6, 0.2, 0.2]))
    ind = np.zeros(n, dtype=np.int64)
    if code:
        ind[int(rng.integers(0, n)) :] = code
    return {
        "speed": speed.astype(np.float32)[None],
        "curvature": curv.astype(np.float32)[None],
        "indicator": ind[None],
        "vehicle_type": np.array([vehicle_type], dtype=np.int64),
    }


def rollout_scaled(speed: float, curv: float, rng: np.random.Generator) -> np.ndarray:
    """[T,2] constant speed/curvature rollout (ego frame at now) / TRAJ_SCALE."""
    v = max(0.0, speed + rng.normal(0.0, 1.0))
    k = curv + rng.normal(0.0, 0.01)
    s = v * bm.STEP_S * np.arange(1, bm.STEPS + 1)
    if abs(k) < 1e-6:
        x, y = s, 0.5 * k * s * s
    else:
        x, y = np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k
    return np.stack([x, y], axis=-1) / np.array(bm.TRAJ_SCALE)


def flow_inputs(hist: dict[str, np.ndarray], tokens: np.ndarray, rng: np.random.Generator, first: bool):
    t = rng.uniform(0.0, 1.0, bm.K)
    x0 = rng.normal(0.0, 1.0, (bm.K, bm.STEPS, 2))
    x1 = np.stack([rollout_scaled(float(hist["speed"][0, -1]), float(hist["curvature"][0, -1]), rng) for _ in range(bm.K)])
    if first:
        t[0], x0[0] = 0.0, 0.0
    x_t = (1.0 - t)[:, None, None] * x0 + t[:, None, None] * x1
    return {"tokens": tokens, "x_t": x_t.astype(np.float32), "t": t.astype(np.float32)}


def torch_run(model: torch.nn.Module, feeds: dict[str, np.ndarray], names: list[str]) -> list[np.ndarray]:
    with torch.no_grad():
        out = model(*(torch.from_numpy(feeds[n]) for n in names))
    out = out if isinstance(out, tuple) else (out,)
    return [o.numpy() for o in out]


def make_inputs(models_dir: str, models: dict[str, torch.nn.Module]) -> dict[str, list[dict[str, np.ndarray]]]:
    enc = session(os.path.join(models_dir, "blind", "encoder.onnx"))
    rng = np.random.default_rng(HISTORY_SEED)
    hists, tokens, skipped = [], [], 0
    while len(hists) < N_SETS:
        h = history(rng, vehicle_type=len(hists) % bm.N_VEHICLE_TYPES)
        tok = enc.run(["tokens"], h)[0]
        gaps = models["ar_head"].decode_margins(torch.from_numpy(tok))
        if (gaps["argmax_logit_gap"] < MIN_LOGIT_GAP or gaps["topk_prob_gap"] < MIN_PROB_GAP
                or gaps["expected_curvature_gap"] < MIN_CURV_GAP):
            skipped += 1
            continue
        hists.append(h)
        tokens.append(tok)
        print(f"   set {len(hists) - 1}: vehicle {int(h['vehicle_type'][0])}, "
              f"speed {h['speed'][0, 0]:.1f}->{h['speed'][0, -1]:.1f} m/s, "
              f"curv {h['curvature'][0, -1]:+.4f} 1/m, indicator {h['indicator'][0].tolist()}, "
              f"AR margins: argmax logit gap {gaps['argmax_logit_gap']:.2e}, top-k prob gap {gaps['topk_prob_gap']:.2e}"
              + (f", expected curvature gap {gaps['expected_curvature_gap']:.2e} 1/m"
                 if math.isfinite(gaps["expected_curvature_gap"]) else ""))
    print(f"   ({skipped} candidate histories skipped for near ties)")
    frng = np.random.default_rng(FLOW_SEED)
    flows = [flow_inputs(h, tok, frng, first=(i == 0)) for i, (h, tok) in enumerate(zip(hists, tokens))]
    return {
        "encoder": hists,
        "ar_head": [{"tokens": t} for t in tokens],
        "flow_head": flows,
    }


def write_all(models_dir: str, exported: list[tuple[str, str]], models: dict[str, torch.nn.Module]) -> None:
    sets = make_inputs(models_dir, models)
    for rel, key in exported:
        path = os.path.join(models_dir, rel)
        graph = onnx.load(path).graph
        in_names = [i.name for i in graph.input]
        out_names = [o.name for o in graph.output]
        sess = session(path)
        out_dir = path[: -len(".onnx")]
        shutil.rmtree(out_dir, ignore_errors=True)
        max_err, int_ok = 0.0, True
        for n, feeds in enumerate(sets["ar_head" if key.startswith("ar_head") else key]):
            feeds = {k: feeds[k] for k in in_names}
            outs = sess.run(out_names, feeds)
            ref = torch_run(models[key], feeds, in_names)
            for o, r in zip(outs, ref):
                assert o.shape == r.shape and o.dtype == r.dtype, (rel, o.shape, r.shape, o.dtype, r.dtype)
                if o.dtype == np.int64:
                    int_ok &= bool((o == r).all())
                else:
                    max_err = max(max_err, float(np.abs(o - r).max()))
            d = os.path.join(out_dir, f"test_data_set_{n}")
            os.makedirs(d)
            for j, name in enumerate(in_names):
                with open(os.path.join(d, f"input_{j}.pb"), "wb") as f:
                    f.write(numpy_helper.from_array(feeds[name], name).SerializeToString())
            for j, (name, o) in enumerate(zip(out_names, outs)):
                with open(os.path.join(d, f"output_{j}.pb"), "wb") as f:
                    f.write(numpy_helper.from_array(o, name).SerializeToString())
        ints = "" if all(o.type.tensor_type.elem_type != onnx.TensorProto.INT64 for o in graph.output) else (
            ", int64 identical" if int_ok else ", INT64 MISMATCH"
        )
        print(f"   models/{rel}: {N_SETS} sets, ORT vs torch max abs err {max_err:.2e}{ints}")
        if not int_ok:
            raise SystemExit(f"int64 outputs of {rel} differ between onnxruntime and PyTorch")


def main() -> int:
    import argparse

    import export

    ap = argparse.ArgumentParser(description="Golden sets for the exported graphs (the .onnx files must exist).")
    ap.add_argument("--weights", default=None, help="as for export.py: the weights the .onnx files were exported with")
    args = ap.parse_args()
    torch.set_num_threads(1)
    # The curvature rule the files were exported with ("argmax" before it was recorded).
    meta = onnx.load(os.path.join(export.MODELS_DIR, "blind", "ar_head.onnx"), load_external_data=False).metadata_props
    decode = next((p.value for p in meta if p.key == "blind.curvature_decode"), "argmax")
    models = bm.build_models(export.SEED, export.weights_path(args.weights), curvature_decode=decode)
    write_all(export.MODELS_DIR, [(rel, key) for rel, key, _, _ in export.EXPORTS], models)
    return 0


if __name__ == "__main__":
    sys.exit(main())
