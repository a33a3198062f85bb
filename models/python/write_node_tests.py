"""Write the ONNX backend node tests for the ops BLInD needs to tests/onnx-node/.

The onnx wheel no longer ships the node-test files; it builds them in memory
(onnx.backend.test.case.node.collect_testcases). This script writes them out in
the standard layout:

    tests/onnx-node/<test_name>/model.onnx
    tests/onnx-node/<test_name>/test_data_set_N/input_K.pb, output_K.pb

A case is written when every node of its graph (including "_expanded" function
bodies) is a default-domain op from OPS below, it has no subgraphs, and all of
its inputs/outputs are plain tensors. Cases larger than MAX_CASE_BYTES are
skipped and listed. The output folder is deleted first; the global numpy RNG is
seeded because some onnx test generators draw unseeded random data, so a rerun
gives byte-identical files.

Run from the repository root:
    models/python/.venv/bin/python models/python/write_node_tests.py
"""

from __future__ import annotations

import collections
import os
import shutil
import sys

import numpy as np
import onnx
from onnx import TensorProto, numpy_helper
from onnx.backend.test.case import node as node_cases

OPS = """
MatMul Gemm Add Sub Mul Div Pow Sqrt Erf Gelu Tanh Sigmoid Softmax
LayerNormalization ReduceMean Attention GRU Gather ArgMax TopK Split Slice
Concat Reshape Transpose Unsqueeze Squeeze Expand Where Equal Cast Shape
ConstantOfShape Constant Identity Mod Cos Sin CumSum Relu Range Neg Exp Less
Not ReduceSum Max Min Clip
QuantizeLinear DequantizeLinear MatMulInteger DynamicQuantizeLinear
""".split()

MAX_CASE_BYTES = 1 << 20

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT_DIR = os.path.join(REPO_ROOT, "tests", "onnx-node")
README = f"""\
# ONNX backend node tests (generated)

The onnx {onnx.__version__} backend node tests whose graphs use only the ops the BLInD models need,
in the standard layout `<test_name>/model.onnx` + `test_data_set_N/{{input,output}}_K.pb`
(serialized TensorProto named after the graph inputs/outputs; reference tolerances rtol 1e-3, atol 1e-7).
Regenerate (deletes this folder first): `models/python/.venv/bin/python models/python/write_node_tests.py`.
"""


def graph_ops(graph: onnx.GraphProto) -> list[tuple[str, str, bool]]:
    """(domain, op_type, has_subgraph) for every node."""
    out = []
    for n in graph.node:
        has_sub = any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS) for a in n.attribute)
        out.append((n.domain, n.op_type, has_sub))
    return out


def skip_reason(case) -> str | None:
    model = case.model
    if model is None or not case.data_sets:
        return "no model/data"
    if model.functions:
        return "model-local functions"
    for domain, op, has_sub in graph_ops(model.graph):
        if domain not in ("", "ai.onnx"):
            return f"domain {domain}"
        if op not in OPS:
            return f"op {op}"
        if has_sub:
            return "subgraph"
    for vi in list(model.graph.input) + list(model.graph.output):
        if vi.type.WhichOneof("value") != "tensor_type":
            return "non-tensor io"
    return None


def to_tensor(value, name: str) -> TensorProto:
    if isinstance(value, TensorProto):
        t = TensorProto()
        t.CopyFrom(value)
        t.name = name
        return t
    return numpy_helper.from_array(np.asarray(value), name)


def serialize_case(case) -> dict[str, bytes]:
    """Relative path -> file bytes for one case."""
    files = {"model.onnx": case.model.SerializeToString(deterministic=True)}
    g = case.model.graph
    for i, (inputs, outputs) in enumerate(case.data_sets):
        d = f"test_data_set_{i}"
        for j, v in enumerate(inputs):
            files[f"{d}/input_{j}.pb"] = to_tensor(v, g.input[j].name).SerializeToString(deterministic=True)
        for j, v in enumerate(outputs):
            files[f"{d}/output_{j}.pb"] = to_tensor(v, g.output[j].name).SerializeToString(deterministic=True)
    return files


def main() -> int:
    np.random.seed(0)
    cases = node_cases.collect_testcases(None)
    if os.path.exists(OUT_DIR):
        shutil.rmtree(OUT_DIR)
    os.makedirs(OUT_DIR)

    per_op: collections.Counter[str] = collections.Counter()
    skipped_big: list[tuple[str, int]] = []
    total = 0
    written = 0
    for case in sorted(cases, key=lambda c: c.name):
        if skip_reason(case) is not None:
            continue
        files = serialize_case(case)
        size = sum(len(b) for b in files.values())
        if size > MAX_CASE_BYTES:
            skipped_big.append((case.name, size))
            continue
        for rel, data in files.items():
            path = os.path.join(OUT_DIR, case.name, rel)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "wb") as f:
                f.write(data)
        total += size
        written += 1
        # Attribute the case to the op it tests: the single node's op, or the
        # op named by the test ("test_<op>_..._expanded") for expanded bodies.
        ops = {op for _, op, _ in graph_ops(case.model.graph)}
        if len(case.model.graph.node) == 1:
            per_op[next(iter(ops))] += 1
        else:
            per_op["(expanded) " + case.name.split("_expanded")[0]] += 1

    with open(os.path.join(OUT_DIR, "README.md"), "w") as f:
        f.write(README)

    print(f"onnx {onnx.__version__}: {len(cases)} node cases, wrote {written} to {os.path.relpath(OUT_DIR, REPO_ROOT)}")
    single = {k: v for k, v in per_op.items() if not k.startswith("(expanded)")}
    expanded = sum(v for k, v in per_op.items() if k.startswith("(expanded)"))
    for op in OPS:
        print(f"  {op:20s} {single.get(op, 0)}")
    print(f"  {'(expanded cases)':20s} {expanded}")
    for k in sorted(k for k in per_op if k.startswith("(expanded)")):
        print(f"    {k[len('(expanded) '):]}")
    print(f"total payload {total} bytes")
    for name, size in skipped_big:
        print(f"skipped (> {MAX_CASE_BYTES} bytes): {name} ({size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
