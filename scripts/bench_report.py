"""The bench table: criterion's JSON (ours, and the peak probe) + bench_ort.py's JSON.

Called by scripts/bench-report.sh after both have run; standard library only.
Reads <criterion>/<group>/<case>/new/{estimates,benchmark}.json: median.point_estimate (ns)
and the throughput in elements, which benches/models.rs sets to the case's FLOPs.
"""

import argparse
import json
import sys
from pathlib import Path

CASES = [
    ("graph/encoder", "encoder"),
    ("graph/ar_head", "AR head"),
    ("graph/flow_step", "flow head, 1 step (K=10)"),
    ("pipeline/ar", "AR pipeline (encoder + AR head)"),
    ("pipeline/flow", "flow pipeline (encoder + 10 flow steps)"),
]
# The paper's end-to-end latencies on DRIVE Orin.
BUDGET_NS = {"pipeline/ar": 0.87e6, "pipeline/flow": 2.9e6}
# One Cortex-A78AE core: 2 x 128-bit NEON FMA pipes = 16 f32 FLOP/cycle at 2.2 GHz.
ORIN_PEAK = 16 * 2.2e9


def criterion_case(root: Path, case: str, since: float):
    d = root / case / "new"
    est, bench = d / "estimates.json", d / "benchmark.json"
    if not est.exists() or not bench.exists():
        return None
    if est.stat().st_mtime < since:  # left over from an earlier run
        return None
    e = json.loads(est.read_text())
    median = e["median"]["point_estimate"]
    mad = e["median_abs_dev"]["point_estimate"]
    flops = json.loads(bench.read_text()).get("throughput", {}).get("Elements")
    return median, mad, flops


def fastest_sample(root: Path, case: str) -> float:
    """ns per iteration of the fastest sample: a peak is a best case, and another process on
    the core only ever slows a sample down."""
    d = json.loads((root / case / "new" / "sample.json").read_text())
    return min(t / n for t, n in zip(d["times"], d["iters"]))


def fmt_time(ns) -> str:
    if ns is None:
        return "n/a"
    if ns < 1e6:
        return f"{ns / 1e3:.1f} µs"
    return f"{ns / 1e6:.2f} ms"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--criterion", type=Path, required=True)
    ap.add_argument("--ort", type=Path, required=True)
    ap.add_argument("--since", type=float, default=0.0, help="ignore results older (epoch s)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--context", default="", help="lines printed above the table")
    ap.add_argument("--ours-cpu-per-wall", type=float, help="CPU/wall of the criterion run")
    args = ap.parse_args()

    peaks = {}
    peak_root = args.criterion / "peak"
    if peak_root.is_dir():
        for probe in sorted(p.name for p in peak_root.iterdir()):
            got = criterion_case(args.criterion, f"peak/{probe}", args.since)
            if got and got[2]:
                # FLOP per ns = GFLOP/s
                peaks[probe] = got[2] / fastest_sample(args.criterion, f"peak/{probe}")
    if not peaks:
        print("bench_report: no peak/* results from this run", file=sys.stderr)
        return 1
    peak_probe = max(peaks, key=peaks.get)
    peak = peaks[peak_probe] * 1e9  # FLOP/s
    scale = peak / ORIN_PEAK

    ort = {}
    ort_meta = None
    if args.ort.exists() and args.ort.stat().st_mtime >= args.since:
        ort_meta = json.loads(args.ort.read_text())
        ort = {k: v["median_ns"] for k, v in ort_meta["cases"].items()}

    head = [
        "| case | ours (median) | MFLOP | GFLOP/s | % peak | onnxruntime (median) "
        "| ort / ours | Orin A78AE est. | paper budget | verdict |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    rows = []
    missing = []
    over_peak = False
    for case, label in CASES:
        got = criterion_case(args.criterion, case, args.since)
        if got is None:
            missing.append(case)
            continue
        ns, mad, flops = got
        gflops = flops / ns if flops else None
        ort_ns = ort.get(case)
        orin_ns = ns * scale
        budget = BUDGET_NS.get(case)
        over_peak |= gflops is not None and gflops * 1e9 > peak
        verdict = ""
        if budget is not None:
            verdict = "PASS" if orin_ns <= budget else "MISS"
        rows.append(
            f"| {label} | {fmt_time(ns)} ±{100 * mad / ns:.1f} % "
            f"| {flops / 1e6:.1f} | {gflops:.1f} "
            f"| {100 * gflops * 1e9 / peak:.1f} % | {fmt_time(ort_ns)} "
            f"| {f'{ort_ns / ns:.2f}' if ort_ns else 'n/a'} | {fmt_time(orin_ns)} "
            f"| {f'{budget / 1e6:.2f} ms' if budget else '—'} | {verdict} |"
        )

    notes = [
        f"Peak here: {peak / 1e9:.1f} GFLOP/s f32 on one core "
        f"(FMA probe `peak/{peak_probe}`, its fastest sample; "
        + ", ".join(f"{k} {v:.1f}" for k, v in peaks.items())
        + " GFLOP/s).",
        "Ours: criterion median ± median absolute deviation of its samples. MFLOP: the "
        "generated `FLOPS` consts (pipelines: their sums). ort / ours > 1: we are faster.",
        "**The Orin column is an estimate, not a measurement**: our time here × (peak here / "
        f"35.2 GFLOP/s, one Cortex-A78AE core: 16 f32 FLOP/cycle at 2.2 GHz) = × {scale:.2f}; "
        "it assumes the same fraction of peak on the A78AE as here (memory behaviour and ISA "
        "differences ignored). The paper's budgets are its measured DRIVE Orin latencies.",
    ]
    if ort_meta:
        s, t = ort_meta["session"], ort_meta["process_threads"]
        cpu = [v.get("cpu_per_wall") for v in ort_meta["cases"].values()]
        notes.append(
            f"onnxruntime {ort_meta['onnxruntime']} {', '.join(ort_meta['providers'])}, "
            f"intra-op {s['intra_op_num_threads']}, inter-op {s['inter_op_num_threads']}, "
            f"{s['execution_mode'].split('.')[-1]}, "
            f"{s['graph_optimization_level'].split('.')[-1]}; "
            f"process threads {t['before_sessions']} before the sessions "
            "(`import onnxruntime` starts one), "
            f"{t['while_timing']} while timing; CPU/wall per case "
            f"{min(cpu)}–{max(cpu)}. Its times include the Python call overhead of "
            "`session.run` (and numpy's Euler update in the flow pipeline)."
        )
    else:
        notes.append("onnxruntime: not measured in this run (no venv or bench_ort.py failed).")
    shared = []
    if args.ours_cpu_per_wall is not None:
        notes.append(f"CPU/wall of the criterion run: {args.ours_cpu_per_wall}.")
        if args.ours_cpu_per_wall < 0.9:
            shared.append("criterion")
    if ort_meta and min(v.get("cpu_per_wall", 1.0) for v in ort_meta["cases"].values()) < 0.9:
        shared.append("onnxruntime")
    if shared:
        notes.append(
            "**Noisy run**: another process took this core during the "
            + " and the ".join(shared)
            + " timings (CPU/wall below 0.9); rerun on a quiet machine before quoting."
        )
    if missing:
        notes.append("Not measured in this run: " + ", ".join(missing) + ".")
    if over_peak:
        notes.append("A case above 100 % of peak: the peak probe is wrong; check its assembly.")

    lines = ([args.context, ""] if args.context else []) + head + rows + [""]
    text = "\n".join(lines + [f"- {n}" for n in notes])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("# Bench report\n\n" + text + "\n")
    print(text)
    print(f"\nwrote {args.out}")
    return 0 if not missing else 1


if __name__ == "__main__":
    sys.exit(main())
