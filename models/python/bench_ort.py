"""Times onnxruntime on the shipped BLInD graphs, the reference column of the bench report.

Same cases, same inputs as `benches/models.rs`: golden test set 0 of each graph;
graph/{encoder,ar_head,flow_step}; pipeline/ar = encoder + AR head; pipeline/flow = encoder +
10 sequential flow-head runs with the Euler update x <- x + 0.1 v in numpy (candidate 0 from a
zero base, the others from the same seeded Gaussian bases as the Rust bench, t = step/10).
One core: CPUExecutionProvider, intra- and inter-op threads 1, sequential execution, all graph
optimisations. Per case: warm-up, then single calls until `--seconds` and `--min-reps` are
both reached; the median goes to JSON.

onnxruntime's own int8 builds are timed the same way: the QDQ models of models/fixtures/qdq
(quantize_qdq.py: per-channel int8 weights, uint8 `_u8` or int8 `_s8` activations, which
onnxruntime fuses into its integer kernels), cases `<case>_int8_u8` and `<case>_int8_s8`
(pipelines: every graph of one kind); the report takes the faster kind per case.

    models/python/.venv/bin/python models/python/bench_ort.py --out target/bench/ort.json
"""

import os

# Before numpy loads: its BLAS would start a thread per core (unused here, but they count).
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
from onnx import numpy_helper  # noqa: E402

import euler  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models" / "blind"
QDQ = ROOT / "models" / "fixtures" / "qdq"
INT8_KINDS = ("u8", "s8")
MASK = (1 << 64) - 1


def threads() -> int:
    return len(os.listdir("/proc/self/task")) if os.path.isdir("/proc/self/task") else -1


def golden(graph: str) -> dict:
    """Inputs of test_data_set_0, by tensor name."""
    out = {}
    for f in sorted((MODELS / graph / "test_data_set_0").glob("input_*.pb")):
        t = onnx.TensorProto()
        t.ParseFromString(f.read_bytes())
        out[t.name] = numpy_helper.to_array(t)
    return out


def golden_output(graph: str, name: str) -> np.ndarray:
    for f in sorted((MODELS / graph / "test_data_set_0").glob("output_*.pb")):
        t = onnx.TensorProto()
        t.ParseFromString(f.read_bytes())
        if t.name == name:
            return numpy_helper.to_array(t)
    raise KeyError(name)


def session(graph: str, kind: str | None = None) -> ort.InferenceSession:
    """The f32 graph, or with `kind` its onnxruntime-quantized QDQ fixture."""
    path = MODELS / f"{graph}.onnx" if kind is None else QDQ / f"{graph}_{kind}.onnx"
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def splitmix64(state: int) -> tuple[int, int]:
    state = (state + 0x9E3779B97F4A7C15) & MASK
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return state, z ^ (z >> 31)


def flow_bases(seed: int, k: int, steps: int) -> np.ndarray:
    """[K,steps,2]: candidate 0 zeros, the others N(0,1) by Box-Muller (as benches/models.rs)."""
    base = np.zeros(k * steps * 2, dtype=np.float32)
    state = seed
    for i in range(steps * 2, base.size):
        state, a = splitmix64(state)
        state, b = splitmix64(state)
        u1 = ((a >> 11) + 1) / float(1 << 53)
        u2 = ((b >> 11) + 1) / float(1 << 53)
        base[i] = math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)
    return base.reshape(k, steps, 2)


def timed(fn, seconds: float, min_reps: int, warmup: float) -> dict:
    end = time.perf_counter() + warmup
    while time.perf_counter() < end:
        fn()
    times = []
    cpu0, wall0 = time.process_time(), time.perf_counter()
    end = wall0 + seconds
    while len(times) < min_reps or time.perf_counter() < end:
        t0 = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t0)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    times.sort()
    return {
        "median_ns": statistics.median(times),
        "min_ns": times[0],
        "p90_ns": times[int(0.9 * (len(times) - 1))],
        "reps": len(times),
        # Process CPU time over wall time: about 1 for one busy thread, toward 2 with a
        # second one, below 1 when another process takes this core.
        "cpu_per_wall": round(cpu / wall, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "target" / "bench" / "ort.json")
    ap.add_argument("--seconds", type=float, default=2.0, help="timed seconds per case")
    ap.add_argument("--min-reps", type=int, default=30)
    ap.add_argument("--warmup", type=float, default=0.3, help="warm-up seconds per case")
    args = ap.parse_args()

    threads_before = threads()
    enc, ar, flow = session("encoder"), session("ar_head"), session("flow_head")
    meta = flow.get_modelmeta().custom_metadata_map
    k, steps = int(meta["blind.k"]), int(meta["blind.steps"])
    grid = euler.model_grid(meta)
    base = flow_bases(int(meta["blind.seed"]), k, steps)

    enc_in, ar_in, flow_in = golden("encoder"), golden("ar_head"), golden("flow_head")
    tokens = enc.run(["tokens"], enc_in)[0]
    # The same inputs as the goldens, so the same work: the outputs must match them.
    np.testing.assert_allclose(tokens, golden_output("encoder", "tokens"), rtol=1e-4, atol=1e-5)

    def cases_for(enc, ar, flow, suffix: str) -> dict:
        def ar_pipeline():
            tok = enc.run(["tokens"], enc_in)[0]
            return ar.run(None, {"tokens": tok})

        def flow_pipeline():
            tok = enc.run(["tokens"], enc_in)[0]
            return euler.sample_ort(flow, tok, base, grid)

        return {
            f"graph/encoder{suffix}": lambda: enc.run(None, enc_in),
            f"graph/ar_head{suffix}": lambda: ar.run(None, ar_in),
            f"graph/flow_step{suffix}": lambda: flow.run(None, flow_in),
            f"pipeline/ar{suffix}": ar_pipeline,
            f"pipeline/flow{suffix}": flow_pipeline,
        }

    cases = cases_for(enc, ar, flow, "")
    skipped = {}
    for kind in INT8_KINDS:
        q = [session(g, kind) for g in ("encoder", "ar_head", "flow_head")]
        # Same work as f32: the quantized encoder's tokens stay near the f32 ones (a broken
        # quantized model, not int8 rounding, would fail this: quantize_static's min-max
        # activation ranges give 0.9866 with either activation type on the shipped encoder,
        # where a wrong scale or layout gives far less). A kind that fails is not timed, and
        # the others and f32 still are.
        qt = q[0].run(["tokens"], enc_in)[0]
        cos = float(np.sum(qt * tokens) / (np.linalg.norm(qt) * np.linalg.norm(tokens)))
        if not cos > 0.95:
            skipped[kind] = f"its encoder's tokens are far from f32's (cosine similarity {cos:.4f})"
            print(f"ort int8 {kind}: not timed, {skipped[kind]}", file=sys.stderr)
            continue
        cases.update(cases_for(*q, f"_int8_{kind}"))
    results = {}
    peak_threads = threads()
    for name, fn in cases.items():
        results[name] = timed(fn, args.seconds, args.min_reps, args.warmup)
        peak_threads = max(peak_threads, threads())
        r = results[name]
        print(
            f"ort {name:26} median {r['median_ns'] / 1e3:9.1f} us"
            f"  ({r['reps']} reps, cpu/wall {r['cpu_per_wall']})"
        )

    so = enc.get_session_options()
    report = {
        "onnxruntime": ort.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "providers": enc.get_providers(),
        "session": {
            "intra_op_num_threads": so.intra_op_num_threads,
            "inter_op_num_threads": so.inter_op_num_threads,
            "execution_mode": str(so.execution_mode),
            "graph_optimization_level": str(so.graph_optimization_level),
        },
        # OS threads of this process: before the sessions, and the most seen while timing.
        "process_threads": {"before_sessions": threads_before, "while_timing": peak_threads},
        "cases": results,
        # int8 kinds not timed, with the reason.
        "int8_skipped": skipped,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
