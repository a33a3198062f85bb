"""int8 fixtures: the BLInD graphs quantized by onnxruntime, with onnxruntime golden sets.

Writes models/fixtures/qdq/ (deleted first):
  * <graph>_u8.onnx: onnxruntime.quantization.quantize_static, QDQ format,
    per-channel int8 weights (symmetric), uint8 activations (asymmetric);
  * <graph>_s8.onnx: the same with int8 activations;
  * encoder_dynamic.onnx: quantize_dynamic of the encoder's MatMuls (per-channel
    int8 weights): MatMulInteger fed by DynamicQuantizeLinear;
  * X/test_data_set_N/{input,output}_K.pb next to every X.onnx, N = 0..3,
    outputs from onnxruntime (CPU, 1 thread, default graph optimisations, which
    fuse the QDQ groups into integer kernels such as QLinearMatMul with their
    own requantization rounding);
  * X/unfused/test_data_set_N/: the same inputs, outputs from onnxruntime with
    graph optimisations disabled (every QuantizeLinear/DequantizeLinear run as
    the op it is: the ONNX semantics the reference interpreter implements).

<graph> is encoder, ar_head and flow_head from models/blind. Only MatMul and Gemm
are quantized (the linear layers; everything else stays f32), MinMax calibration
over CALIB_SETS seeded synthetic inputs from make_goldens.py's generators
(different seeds from the golden sets; the heads' tokens come from the f32
encoder). Golden inputs are make_goldens.py's histories and flow inputs.
AR-head histories whose integer outputs (top-k modes, argmax bins) differ
between onnxruntime's fused and unfused (ORT_DISABLE_ALL) executions of the
quantized graph are skipped: their decodes hinge on one rounding step.

Deterministic: every onnxruntime session (calibration included) runs on one
thread, so a rerun gives byte-identical files. Node doc strings and metadata
are stripped and the script fails if a file contains an absolute path.

Run from the repository root (after export.py):
    models/python/.venv/bin/python models/python/quantize_qdq.py
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

import make_goldens as mg

CALIB_SETS = 32
CALIB_HISTORY_SEED = 31337
CALIB_FLOW_SEED = 31338
GRAPHS = ["encoder", "ar_head", "flow_head"]
ACTIVATIONS = {"u8": "QUInt8", "s8": "QInt8"}

MODELS_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT_DIR = os.path.join(MODELS_DIR, "fixtures", "qdq")

_SessionOptions = ort.SessionOptions


def _one_thread_options() -> ort.SessionOptions:
    so = _SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3
    return so


# The calibrator builds its own sessions from onnxruntime.SessionOptions(); one thread makes
# the calibrated ranges (and so the whole file) independent of the machine's core count.
ort.SessionOptions = _one_thread_options

from onnxruntime.quantization import (  # noqa: E402
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_dynamic,
    quantize_static,
)


def session(path: str, optimize: bool = True) -> ort.InferenceSession:
    so = _one_thread_options()
    if not optimize:
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def feeds_for(history_seed: int, flow_seed: int, n: int, encoder: ort.InferenceSession):
    """n sets of inputs per graph: histories, the f32 encoder's tokens, flow inputs."""
    rng = np.random.default_rng(history_seed)
    frng = np.random.default_rng(flow_seed)
    out = {g: [] for g in GRAPHS}
    for i in range(n):
        h = mg.history(rng, vehicle_type=i % 4)
        tok = encoder.run(["tokens"], h)[0]
        out["encoder"].append(h)
        out["ar_head"].append({"tokens": tok})
        out["flow_head"].append(mg.flow_inputs(h, tok, frng, first=(i == 0)))
    return out


class Reader(CalibrationDataReader):
    def __init__(self, feeds: list[dict[str, np.ndarray]]):
        self.feeds = feeds
        self.i = 0

    def get_next(self):
        if self.i >= len(self.feeds):
            return None
        self.i += 1
        return self.feeds[self.i - 1]

    def rewind(self):
        self.i = 0


def clean(path: str, graph: str, how: str) -> None:
    """Strip doc strings, keep the source model's metadata, record how it was quantized."""
    m = onnx.load(path)
    src = onnx.load(os.path.join(MODELS_DIR, "blind", f"{graph}.onnx"))
    m.doc_string = ""
    m.producer_name, m.producer_version = "onnxruntime.quantization", ort.__version__
    m.graph.doc_string = ""
    for n in m.graph.node:
        n.doc_string = ""
        del n.metadata_props[:]
    del m.metadata_props[:]
    for p in src.metadata_props:
        m.metadata_props.add(key=p.key, value=p.value)
    m.metadata_props.add(key="blind.quantization", value=how)
    onnx.checker.check_model(m, full_check=True)
    data = m.SerializeToString(deterministic=True)
    for bad in (b"/root", b"/work", b"/home", b"/tmp", b"site-packages"):
        if bad in data:
            raise SystemExit(f"{path}: contains an absolute path ({bad.decode()})")
    with open(path, "wb") as f:
        f.write(data)


def int_outputs(outs: list[np.ndarray]) -> list[np.ndarray]:
    return [o for o in outs if o.dtype.kind in "iu"]


def write_goldens(path: str, sets: list[dict[str, np.ndarray]]) -> str:
    graph = onnx.load(path).graph
    in_names = [i.name for i in graph.input]
    out_names = [o.name for o in graph.output]
    fused, plain = session(path), session(path, optimize=False)
    out_dir = path[: -len(".onnx")]
    shutil.rmtree(out_dir, ignore_errors=True)
    max_err, int_ok = 0.0, True
    for n, feeds in enumerate(sets):
        feeds = {k: feeds[k] for k in in_names}
        outs = fused.run(out_names, feeds)
        ref = plain.run(out_names, feeds)
        for o, r in zip(outs, ref):
            if o.dtype.kind in "iu":
                int_ok &= bool((o == r).all())
            else:
                max_err = max(max_err, float(np.abs(o - r).max()))
        for d, values in ((out_dir, outs), (os.path.join(out_dir, "unfused"), ref)):
            d = os.path.join(d, f"test_data_set_{n}")
            os.makedirs(d)
            for j, name in enumerate(in_names):
                with open(os.path.join(d, f"input_{j}.pb"), "wb") as f:
                    f.write(numpy_helper.from_array(feeds[name], name).SerializeToString())
            for j, (name, o) in enumerate(zip(out_names, values)):
                with open(os.path.join(d, f"output_{j}.pb"), "wb") as f:
                    f.write(numpy_helper.from_array(o, name).SerializeToString())
    ints = "" if not int_outputs(outs) else (", integers identical" if int_ok else ", INTEGERS DIFFER")
    return f"fused vs unfused onnxruntime: max abs {max_err:.3e}{ints}"


def ar_golden_sets(path: str, candidates: list[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """The first N_SETS candidates whose integer outputs agree between fused and unfused ORT."""
    fused, plain = session(path), session(path, optimize=False)
    keep, skipped = [], 0
    for feeds in candidates:
        a = int_outputs(fused.run(None, feeds))
        b = int_outputs(plain.run(None, feeds))
        if all((x == y).all() for x, y in zip(a, b)):
            keep.append(feeds)
            if len(keep) == mg.N_SETS:
                break
        else:
            skipped += 1
    if len(keep) < mg.N_SETS:
        raise SystemExit(f"{path}: only {len(keep)} golden candidates decode alike fused and unfused")
    print(f"   {os.path.relpath(path, MODELS_DIR)}: {skipped} candidate histories skipped (fused/unfused integer outputs differ)")
    return keep


def op_histogram(path: str) -> str:
    ops: dict[str, int] = {}
    for n in onnx.load(path).graph.node:
        ops[n.op_type] = ops.get(n.op_type, 0) + 1
    keep = ("QuantizeLinear", "DequantizeLinear", "MatMul", "Gemm", "MatMulInteger", "DynamicQuantizeLinear")
    return ", ".join(f"{k} {ops[k]}" for k in keep if k in ops)


def main() -> int:
    np.random.seed(0)
    shutil.rmtree(OUT_DIR, ignore_errors=True)
    os.makedirs(OUT_DIR)
    encoder = session(os.path.join(MODELS_DIR, "blind", "encoder.onnx"))
    calib = feeds_for(CALIB_HISTORY_SEED, CALIB_FLOW_SEED, CALIB_SETS, encoder)
    # Golden candidates: make_goldens.py's seeds, and spares for the AR head's filter: on the
    # trained u8 head onnxruntime's fused and unfused executions decode alike on ~3 % of them.
    golden = feeds_for(mg.HISTORY_SEED, mg.FLOW_SEED, 64 * mg.N_SETS, encoder)
    with tempfile.TemporaryDirectory() as tmp:
        for graph in GRAPHS:
            src = os.path.join(MODELS_DIR, "blind", f"{graph}.onnx")
            for tag, act in ACTIVATIONS.items():
                out = os.path.join(OUT_DIR, f"{graph}_{tag}.onnx")
                quantize_static(
                    src,
                    os.path.join(tmp, "q.onnx"),
                    Reader(calib[graph]),
                    quant_format=QuantFormat.QDQ,
                    op_types_to_quantize=["MatMul", "Gemm"],
                    per_channel=True,
                    activation_type=getattr(QuantType, act),
                    weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax,
                )
                shutil.copy(os.path.join(tmp, "q.onnx"), out)
                clean(out, graph, f"quantize_static QDQ, MinMax over {CALIB_SETS} sets, per-channel int8 weights, {act} activations, MatMul+Gemm")
                sets = ar_golden_sets(out, golden[graph]) if graph == "ar_head" else golden[graph][: mg.N_SETS]
                msg = write_goldens(out, sets)
                print(f"   {os.path.relpath(out, MODELS_DIR)}: {op_histogram(out)}; {msg}")
        out = os.path.join(OUT_DIR, "encoder_dynamic.onnx")
        quantize_dynamic(
            os.path.join(MODELS_DIR, "blind", "encoder.onnx"),
            os.path.join(tmp, "d.onnx"),
            op_types_to_quantize=["MatMul"],
            per_channel=True,
            # 7-bit weights: onnxruntime's uint8 x int8 MatMulInteger kernel on x86 without
            # VNNI adds pairs of products in saturating 16-bit lanes (vpmaddubsw), so with
            # full-range weights its result is not the exact integer product the op defines
            # (measured on stage 3's encoder: off by up to 17,869 in the first QKV product,
            # where the interpreter equals NumPy's exact sum). 255 * 63 * 2 fits in 16 bits.
            reduce_range=True,
            weight_type=QuantType.QInt8,
        )
        shutil.copy(os.path.join(tmp, "d.onnx"), out)
        clean(out, "encoder", "quantize_dynamic, per-channel 7-bit int8 weights (reduce_range), MatMul")
        msg = write_goldens(out, golden["encoder"][: mg.N_SETS])
        print(f"   {os.path.relpath(out, MODELS_DIR)}: {op_histogram(out)}; {msg}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
