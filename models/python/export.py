"""Export the BLInD graphs and fixtures to ONNX, then write their golden test sets.

Run from the repository root (regenerates models/blind/ and models/fixtures/
from scratch; byte-identical on every run):

    models/python/.venv/bin/python models/python/export.py [--weights CKPT | --weights random]

--weights defaults to the trained weights models/training/blind_weights.pt
(written by train.py, see models/training/README.md); `random` exports the
random-init network of build_models(seed=0) instead.

Writes
    models/blind/{encoder,ar_head,flow_head}.onnx          dynamo exporter, opset 20
    models/fixtures/legacy17/{encoder,ar_head,flow_head,ar_head_nngru}.onnx
                                                           legacy exporter, opset 17
    models/fixtures/dynamo23/{encoder,flow_head}.onnx      dynamo exporter, opset 23 (Attention op)
and, next to every X.onnx, X/test_data_set_N/{input,output}_K.pb (make_goldens.py).

All files share the same weights; ar_head_nngru is ar_head with its GRUCell swapped for an nn.GRU holding the same
weights, so it must reproduce ar_head's outputs exactly.
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import os
import shutil
import sys
import warnings

import onnx
import torch

import blind_model as bm
import make_goldens

SEED = 0
MODELS_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPO_ROOT = os.path.dirname(MODELS_DIR)
OUT_DIRS = ("blind", "fixtures")
FORBIDDEN = (b"/root", b"/work", b"/home", b"site-packages")
DEFAULT_WEIGHTS = os.path.join(MODELS_DIR, "training", "blind_weights.pt")
TRAINING_NOTE = os.path.join(MODELS_DIR, "training", "weights.txt")

IO_NAMES = {
    "encoder": (["speed", "curvature", "indicator", "vehicle_type"], ["tokens"]),
    "ar_head": (["tokens"], ["mode_prob", "speed_bin", "curvature_bin"]),
    "ar_head_nngru": (["tokens"], ["mode_prob", "speed_bin", "curvature_bin"]),
    "flow_head": (["tokens", "x_t", "t"], ["velocity"]),
}

# (path under models/, model key, exporter, opset)
EXPORTS = [
    ("blind/encoder.onnx", "encoder", "dynamo", 20),
    ("blind/ar_head.onnx", "ar_head", "dynamo", 20),
    ("blind/flow_head.onnx", "flow_head", "dynamo", 20),
    ("fixtures/legacy17/encoder.onnx", "encoder", "legacy", 17),
    ("fixtures/legacy17/ar_head.onnx", "ar_head", "legacy", 17),
    ("fixtures/legacy17/flow_head.onnx", "flow_head", "legacy", 17),
    ("fixtures/legacy17/ar_head_nngru.onnx", "ar_head_nngru", "legacy", 17),
    ("fixtures/dynamo23/encoder.onnx", "encoder", "dynamo", 23),
    ("fixtures/dynamo23/flow_head.onnx", "flow_head", "dynamo", 23),
]


def floats_json(xs) -> str:
    return json.dumps([float(x) for x in xs], separators=(",", ":"))


def weights_path(arg: str | None) -> str | None:
    """None for random init, else the checkpoint path."""
    if arg == "random":
        return None
    return arg or DEFAULT_WEIGHTS


def training_note() -> str:
    with open(TRAINING_NOTE, encoding="utf-8") as f:
        return " ".join(f.read().split())


def metadata(key: str, exporter: str, opset: int, trained: bool = False, modes: int = bm.MODES,
             curvature_decode: str = bm.CURVATURE_DECODE) -> dict[str, str]:
    graph = "ar_head" if key.startswith("ar_head") else key
    md = {
        "blind.graph": graph,
        "blind.seed": str(SEED),
        "blind.weights": "trained" if trained else "random-init",
        "blind.export": f"{exporter}-opset{opset}",
    }
    if trained:
        md["blind.training"] = training_note()
    if key == "ar_head_nngru":
        md["blind.variant"] = "nn_gru"
    if graph == "encoder":
        md.update(
            {
                "blind.history_len": str(bm.HISTORY_LEN),
                "blind.dt_s": repr(bm.HISTORY_DT_S),
                "blind.token_order": "step-major: token 3*i+v for step i (oldest first), "
                "v=0 speed,1 curvature,2 indicator; token 36 vehicle type",
            }
        )
    if graph == "ar_head":
        md.update(
            {
                "blind.modes": str(modes),
                "blind.k": str(bm.K),
                "blind.steps": str(bm.STEPS),
                "blind.step_s": repr(bm.STEP_S),
                "blind.horizon_s": repr(bm.HORIZON_S),
                "blind.speed_bin_centers": floats_json(bm.speed_bin_centers()),
                "blind.speed_bin_values": floats_json(bm.speed_bin_values()),
                "blind.curvature_bin_centers": floats_json(bm.curvature_bin_centers()),
                "blind.curvature_bin_edges": floats_json(bm.curvature_bin_edges()),
                "blind.curvature_decode": curvature_decode,
            }
        )
    if graph == "flow_head":
        md.update(
            {
                "blind.k": str(bm.K),
                "blind.steps": str(bm.STEPS),
                "blind.step_s": repr(bm.STEP_S),
                "blind.horizon_s": repr(bm.HORIZON_S),
                "blind.euler_steps": str(bm.EULER_STEPS),
                "blind.euler_schedule": bm.EULER_SCHEDULE,
                "blind.traj_scale": json.dumps(list(bm.TRAJ_SCALE)),
                "blind.flow_convention": "x_t=(1-t)*x0+t*x1, x0 base (zero for candidate 0, "
                "else N(0,1)), x1 = trajectory/traj_scale; velocity ~ x1-x0; Euler t=0->1",
            }
        )
    return md


def example_args(key: str) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    tokens = torch.randn(1, 37, bm.D_MODEL, generator=g)
    if key == "encoder":
        return (
            torch.rand(1, bm.HISTORY_LEN, generator=g) * 30.0,
            torch.randn(1, bm.HISTORY_LEN, generator=g) * 0.02,
            torch.zeros(1, bm.HISTORY_LEN, dtype=torch.long),
            torch.zeros(1, dtype=torch.long),
        )
    if key.startswith("ar_head"):
        return (tokens,)
    return (tokens, torch.randn(bm.K, bm.STEPS, 2, generator=g), torch.rand(bm.K, generator=g))


def export_one(model: torch.nn.Module, key: str, exporter: str, opset: int) -> onnx.ModelProto:
    inputs, outputs = IO_NAMES[key]
    args = example_args(key)
    # Exported with autograd enabled on purpose: under torch.no_grad()
    # nn.MultiheadAttention takes its fused fast path, which the legacy
    # exporter cannot translate.
    if exporter == "dynamo":
        prog = torch.onnx.export(
            model,
            args,
            dynamo=True,
            opset_version=opset,
            external_data=False,
            input_names=inputs,
            output_names=outputs,
            verbose=False,
        )
        return prog.model_proto
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            args,
            buf,
            dynamo=False,
            opset_version=opset,
            input_names=inputs,
            output_names=outputs,
            do_constant_folding=True,
        )
    return onnx.load_from_string(buf.getvalue())


def _clean_graph(g: onnx.GraphProto) -> None:
    g.doc_string = ""
    del g.metadata_props[:]
    for vi in list(g.input) + list(g.output) + list(g.value_info):
        vi.doc_string = ""
        del vi.metadata_props[:]
    for t in g.initializer:
        t.doc_string = ""
        del t.metadata_props[:]
    for n in g.node:
        n.doc_string = ""
        del n.metadata_props[:]
        for a in n.attribute:
            a.doc_string = ""
            if a.type == onnx.AttributeProto.GRAPH:
                _clean_graph(a.g)
            elif a.type == onnx.AttributeProto.GRAPHS:
                for sg in a.graphs:
                    _clean_graph(sg)


def postprocess(m: onnx.ModelProto, md: dict[str, str]) -> onnx.ModelProto:
    """Drop stack traces / source paths, set the interpretation metadata."""
    m.doc_string = ""
    _clean_graph(m.graph)
    for f in m.functions:
        f.doc_string = ""
        del f.metadata_props[:]
        for n in f.node:
            n.doc_string = ""
            del n.metadata_props[:]
    del m.metadata_props[:]
    onnx.helper.set_model_props(m, dict(sorted(md.items())))
    return m


def op_histogram(g: onnx.GraphProto) -> collections.Counter[str]:
    c: collections.Counter[str] = collections.Counter()
    for n in g.node:
        c[n.op_type if n.domain in ("", "ai.onnx") else f"{n.domain}::{n.op_type}"] += 1
        for a in n.attribute:
            if a.type == onnx.AttributeProto.GRAPH:
                c += op_histogram(a.g)
    return c


def check(path: str) -> str:
    m = onnx.load(path)
    onnx.checker.check_model(m, full_check=True)
    inferred = onnx.shape_inference.infer_shapes(m, check_type=True, strict_mode=True, data_prop=True)
    vis = list(inferred.graph.value_info) + list(inferred.graph.output)
    static = sum(
        1
        for v in vis
        if v.type.HasField("tensor_type")
        and v.type.tensor_type.HasField("shape")
        and all(d.HasField("dim_value") for d in v.type.tensor_type.shape.dim)
    )
    return f"checker ok, shape inference ok, {static}/{len(vis)} tensors static"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Export the BLInD graphs, fixtures and goldens.")
    ap.add_argument("--weights", default=None,
                    help="train.py checkpoint (default models/training/blind_weights.pt); 'random' for random init")
    ap.add_argument("--curvature-decode", choices=bm.CURVATURE_DECODES, default=bm.CURVATURE_DECODE,
                    help="how the AR decode picks each curvature bin: the most probable one (argmax, the paper's "
                         "greedy decode) or the one nearest the expected curvature (expected); default %(default)s")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    weights = weights_path(args.weights)
    for d in OUT_DIRS:
        shutil.rmtree(os.path.join(MODELS_DIR, d), ignore_errors=True)
    models = bm.build_models(SEED, weights, curvature_decode=args.curvature_decode)
    print("weights:", os.path.relpath(weights, REPO_ROOT) if weights else "random-init (seed 0)")

    all_ops: collections.Counter[str] = collections.Counter()
    written: list[tuple[str, str]] = []
    for rel, key, exporter, opset in EXPORTS:
        m = export_one(models[key], key, exporter, opset)
        m = postprocess(m, metadata(key, exporter, opset, trained=weights is not None, modes=models["ar_head"].modes,
                                    curvature_decode=args.curvature_decode))
        path = os.path.join(MODELS_DIR, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        data = m.SerializeToString(deterministic=True)
        with open(path, "wb") as f:
            f.write(data)
        hist = op_histogram(m.graph)
        all_ops += hist
        opsets = ",".join(f"{o.domain or 'ai.onnx'}:{o.version}" for o in m.opset_import)
        print(f"\n== models/{rel}  ({len(data)} bytes, ir {m.ir_version}, opset {opsets}, "
              f"{len(m.graph.node)} nodes, {len(m.graph.initializer)} initializers)")
        print("   " + check(path))
        print("   " + ", ".join(f"{op} {n}" for op, n in sorted(hist.items(), key=lambda kv: (-kv[1], kv[0]))))
        written.append((rel, key))

    print("\nop types across all files:", " ".join(sorted(all_ops)))

    print("\n== goldens (onnxruntime CPU, 1 thread) vs PyTorch")
    make_goldens.write_all(MODELS_DIR, written, models)

    bad = []
    for d in OUT_DIRS:
        for root, _, files in os.walk(os.path.join(MODELS_DIR, d)):
            for fn in files:
                p = os.path.join(root, fn)
                with open(p, "rb") as f:
                    blob = f.read()
                bad += [f"{os.path.relpath(p, REPO_ROOT)}: {s.decode()}" for s in FORBIDDEN if s in blob]
    if bad:
        print("FORBIDDEN strings found:\n  " + "\n  ".join(bad))
        return 1
    print("\nno file contains " + ", ".join(s.decode() for s in FORBIDDEN))
    return 0


if __name__ == "__main__":
    sys.exit(main())
