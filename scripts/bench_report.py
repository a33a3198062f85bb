"""The bench table: criterion's JSON (ours, tract, the interpreter, the peak probes) +
bench_ort.py's JSON.

Called by scripts/bench-report.sh after both have run; standard library only.
Reads <criterion>/<group>/<case>/new/{estimates,benchmark}.json: median.point_estimate (ns)
and the throughput in elements, which benches/models.rs sets to the case's FLOPs; and the
bench's work file (BENCH_WORK_JSON): per module case its FLOPs and the part done in int8 GEMMs.
"""

import argparse
import json
import sys
from pathlib import Path

# (criterion case, the interpreter's case, label)
CASES = [
    ("graph/encoder", "interp/encoder", "encoder"),
    ("graph/ar_head", "interp/ar_head", "AR head"),
    ("graph/flow_step", "interp/flow_step", "flow head, 1 step (K=10)"),
    ("pipeline/ar", "interp/pipeline_ar", "AR pipeline (encoder + AR head)"),
    ("pipeline/flow", "interp/pipeline_flow", "flow pipeline (encoder + 10 flow steps)"),
]
# tract's case for each of ours (f32 only: tract runs the ONNX files as they are).
TRACT_CASES = {
    "graph/encoder": "tract/encoder",
    "graph/ar_head": "tract/ar_head",
    "graph/flow_step": "tract/flow_step",
    "pipeline/ar": "tract/pipeline_ar",
    "pipeline/flow": "tract/pipeline_flow",
}
# Builds: case suffix in criterion and bench_ort.py.
BUILDS = [("f32", ""), ("int8", "_int8")]
# onnxruntime's int8 kinds (bench_ort.py: `<case>_int8_<kind>`): uint8 / int8 activations.
ORT_INT8_KINDS = ("u8", "s8")
# The paper's end-to-end latencies on DRIVE Orin.
BUDGET_NS = {"pipeline/ar": 0.87e6, "pipeline/flow": 2.9e6}
# One Cortex-A78AE core at 2.2 GHz: 2 x 128-bit NEON FMA pipes = 16 f32 FLOP/cycle; the same
# pipes with SDOT = 64 int8 ops/cycle (2 x 16 multiply-adds).
ORIN_PEAK = 16 * 2.2e9
ORIN_INT8_PEAK = 64 * 2.2e9
# The target for the int8 pipelines: at least this much faster than our f32 ones.
INT8_TARGET = 2.5
# Largest max/min of one case over the rounds before the report calls the host noisy: quiet
# runs on a shared two-core VM stayed within 1.23×.
NOISY_SPREAD = 1.3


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


def ratio(a, b) -> str:
    return f"{a / b:.2f}" if a and b else "n/a"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--criterion", type=Path, nargs="+", required=True, help="one folder per round"
    )
    ap.add_argument("--ort", type=Path, nargs="+", required=True, help="one file per round")
    ap.add_argument("--work", type=Path, help="the bench's BENCH_WORK_JSON file")
    ap.add_argument("--since", type=float, default=0.0, help="ignore results older (epoch s)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--context", default="", help="lines printed above the table")
    ap.add_argument(
        "--ours-cpu-per-wall", type=float, help="CPU/wall of the criterion runs (the lowest)"
    )
    args = ap.parse_args()

    # peak/<isa> (f32 FMA) and peak/int8_<isa> (int8 dot products), each its fastest sample.
    peaks, int8_peaks = {}, {}
    for root in args.criterion:
        peak_root = root / "peak"
        if not peak_root.is_dir():
            continue
        for probe in sorted(p.name for p in peak_root.iterdir()):
            got = criterion_case(root, f"peak/{probe}", args.since)
            if got and got[2]:
                # ops per ns = Gops/s; the fastest over the rounds
                rate = got[2] / fastest_sample(root, f"peak/{probe}")
                into = int8_peaks if probe.startswith("int8_") else peaks
                into[probe] = max(rate, into.get(probe, 0.0))
    if not peaks:
        print("bench_report: no peak/* results from this run", file=sys.stderr)
        return 1
    peak_probe = max(peaks, key=peaks.get)
    peak = peaks[peak_probe] * 1e9  # FLOP/s
    scale = peak / ORIN_PEAK
    int8_probe = max(int8_peaks, key=int8_peaks.get) if int8_peaks else None
    int8_peak = int8_peaks[int8_probe] * 1e9 if int8_probe else None  # int8 op/s

    work = {}
    if args.work and args.work.exists() and args.work.stat().st_mtime >= args.since:
        work = json.loads(args.work.read_text())

    # Per case the smallest median over the rounds, on both sides: a round alternates
    # onnxruntime and ours, so a slow period of a shared host slows one round of one side,
    # and the minimum keeps the round it spared. `spread` is the largest max/min over rounds.
    ort = {}
    ort_meta = None
    spread = {"onnxruntime": 1.0, "criterion": 1.0}
    # Each round's onnxruntime results in round order (None: no results from this run).
    ort_by_round = [
        json.loads(f.read_text()) if f.exists() and f.stat().st_mtime >= args.since else None
        for f in args.ort
    ]
    ort_rounds = [r for r in ort_by_round if r is not None]
    if ort_rounds:
        ort_meta = ort_rounds[0]
        for meta in ort_rounds:
            for k, v in meta["cases"].items():
                ort.setdefault(k, []).append(v["median_ns"])
        for k, v in ort.items():
            spread["onnxruntime"] = max(spread["onnxruntime"], max(v) / min(v))
        ort = {k: min(v) for k, v in ort.items()}
    ort_cpu = [c.get("cpu_per_wall", 1.0) for m in ort_rounds for c in m["cases"].values()]

    def measured(case: str):
        """(median, mad, flops) of the round with the smallest median, or None."""
        got = [g for r in args.criterion if (g := criterion_case(r, case, args.since))]
        if not got:
            return None
        medians = [g[0] for g in got]
        spread["criterion"] = max(spread["criterion"], max(medians) / min(medians))
        return min(got)

    def ort_int8(case: str):
        """onnxruntime's faster int8 kind on this case: (ns, kind) or (None, None)."""
        got = [(ort[f"{case}_int8_{k}"], k) for k in ORT_INT8_KINDS if f"{case}_int8_{k}" in ort]
        return min(got) if got else (None, None)

    def model_seconds(flops: int, int8_ops: int, f32_peak: float, i8_peak: float) -> float:
        """The time the case takes at the given peaks: its int8 GEMM ops at the int8 peak,
        the rest of its FLOPs at the f32 peak."""
        return int8_ops / i8_peak + (flops - int8_ops) / f32_peak

    folded_view = []  # (label, folded MFLOP, GFLOP/s, % peak) of the f32 builds
    head = [
        "| case | build | ours (median) | MFLOP | GFLOP/s | % peak | our f32 / ours "
        "| onnxruntime f32 | ort f32 / ours | onnxruntime int8 | ort int8 / ours "
        "| tract f32 | tract / ours | interpreter | interp / ours | Orin A78AE est. | paper budget | verdict |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    rows = []
    missing = []
    over_peak = False
    speedups = {}
    int8_kinds = set()
    for case, interp_case, label in CASES:
        f32_ns = None
        # tract runs the f32 ONNX files: one time per case, for both builds' rows.
        tract = measured(TRACT_CASES[case])
        if tract is None:
            missing.append(TRACT_CASES[case])
        tract_ns = tract[0] if tract else None
        for build, sfx in BUILDS:
            got = measured(case + sfx)
            if got is None:
                missing.append(case + sfx)
                continue
            ns, mad, flops = got
            if build == "f32":
                f32_ns = ns
            gflops = flops / ns if flops else None
            ort_ns = ort.get(case)
            ort8_ns, ort8_kind = ort_int8(case)
            if ort8_kind:
                int8_kinds.add(ort8_kind)
            interp = measured(interp_case + sfx)
            if interp is None:
                missing.append(interp_case + sfx)
            interp_ns = interp[0] if interp else None
            # % peak and the Orin estimate: the same fraction of peak there as here; for int8
            # builds the peak is the mix of the int8 peak (their int8 GEMM ops) and the f32
            # peak (the rest), see the notes.
            pct, orin_ns = None, None
            int8_ops = work.get(case + sfx, {}).get("int8_ops")
            if build == "f32":
                pct = gflops * 1e9 / peak if gflops else None
                orin_ns = ns * scale
                over_peak |= gflops is not None and gflops * 1e9 > peak
                folded = work.get(case, {}).get("folded_flops")
                if folded:
                    folded_view.append((label, folded / 1e6, folded / ns, folded / ns * 1e9 / peak))
            elif int8_ops is not None and int8_peak and flops:
                here = model_seconds(flops, int8_ops, peak, int8_peak)
                orin = model_seconds(flops, int8_ops, ORIN_PEAK, ORIN_INT8_PEAK)
                pct = here * 1e9 / ns
                orin_ns = ns * orin / here
                over_peak |= pct > 1
            budget = BUDGET_NS.get(case)
            verdict = ""
            if budget is not None and orin_ns is not None:
                verdict = "PASS" if orin_ns <= budget else "MISS"
            if build == "int8" and f32_ns:
                speedups[case] = f32_ns / ns
            rows.append(
                f"| {label} | {build} | {fmt_time(ns)} ±{100 * mad / ns:.1f} % "
                f"| {flops / 1e6:.1f} | {gflops:.1f} "
                f"| {f'{100 * pct:.1f} %' if pct is not None else 'n/a'} "
                f"| {ratio(f32_ns, ns)} "
                f"| {fmt_time(ort_ns)} | {ratio(ort_ns, ns)} "
                f"| {fmt_time(ort8_ns)}{f' ({ort8_kind})' if ort8_kind else ''} "
                f"| {ratio(ort8_ns, ns)} "
                f"| {fmt_time(tract_ns)} | {ratio(tract_ns, ns)} "
                f"| {fmt_time(interp_ns)} | {ratio(interp_ns, ns)} "
                f"| {fmt_time(orin_ns)} "
                f"| {f'{budget / 1e6:.2f} ms' if budget else '—'} | {verdict} |"
            )

    notes = [
        f"Peak here: {peak / 1e9:.1f} GFLOP/s f32 on one core "
        f"(FMA probe `peak/{peak_probe}`, its fastest sample; "
        + ", ".join(f"{k} {v:.1f}" for k, v in peaks.items())
        + " GFLOP/s)"
        + (
            f"; int8 {int8_peak / 1e9:.1f} Gop/s (dot-product probe `peak/{int8_probe}`, "
            f"{int8_peak / peak:.1f} × the f32 peak)."
            if int8_peak
            else "; no int8 peak probe in this run."
        ),
        "Ours: criterion median ± median absolute deviation of its samples. MFLOP: the "
        "generated `FLOPS` consts (pipelines: their sums; int8 builds count an int8 "
        "multiply-add as 2 like an f32 one). x / ours > 1: ours is faster than x. "
        "tract: tract-onnx's optimised plan on the same ONNX files and inputs (f32; the int8 "
        "rows compare with the same f32 time), the whole flow graph per Euler step as "
        "onnxruntime. Interpreter: the compiler's reference interpreter on the same graphs (f32; int8: the "
        "quantised graph the int8 module was generated from) and inputs; its flow pipeline runs "
        "the whole flow graph per Euler step.",
        "% peak, f32 builds: GFLOP/s over the f32 peak. int8 builds: the time the case would "
        "take at peak (its int8 GEMM ops, the generated `INT8_OPS`, at the int8 peak, the rest "
        "of its FLOPs at the f32 peak) over the measured time.",
        *(
            [
                "The same f32 times with FLOPs counted after folding (the graphs as "
                "`blindc inspect` shows them after folding, before the fusion rewrites "
                "and the sampler's hoisting, the work onnxruntime and tract do; the flow "
                "pipeline counts the whole flow graph ten times): "
                + "; ".join(
                    f"{label.split(' (')[0]} {mf:.1f} MFLOP, {gf:.1f} GFLOP/s, {100 * p:.1f} %"
                    for label, mf, gf, p in folded_view
                )
                + ". The table's MFLOP column counts only the work the generated code does; the "
                "difference is what the rewrites removed (the AR head's products turned into "
                "table lookups, the flow step's keys and values computed once at batch 1 "
                "instead of per candidate and step), and a share above 100 % shows that this "
                "count is not what the core executes."
            ]
            if folded_view
            else []
        ),
        "**The Orin column is an estimate, not a measurement**: the same fraction of peak "
        "there as here (memory behaviour and ISA differences ignored). f32 builds: our time "
        f"here × (f32 peak here / 35.2 GFLOP/s, one Cortex-A78AE core: 16 f32 FLOP/cycle at "
        f"2.2 GHz) = × {scale:.2f}. int8 builds: the measured time split in the proportions "
        "of the at-peak times above, the int8 GEMM share scaled by (int8 peak here / "
        "140.8 Gop/s: 64 int8 ops/cycle at 2.2 GHz)"
        + (f" = × {int8_peak / ORIN_INT8_PEAK:.2f}" if int8_peak else "")
        + f", the rest by × {scale:.2f} as for f32. The paper's budgets are its measured "
        "DRIVE Orin latencies.",
    ]
    if speedups:
        notes.append(
            f"int8 target (pipelines ≥ {INT8_TARGET} × faster than our f32): "
            + "; ".join(
                f"{label.split(' (')[0]} {speedups[case]:.2f} × "
                + ("(met)" if speedups[case] >= INT8_TARGET else "(not met)")
                for case, _, label in CASES
                if case.startswith("pipeline/") and case in speedups
            )
            + "."
        )
    if ort_meta:
        s, t = ort_meta["session"], ort_meta["process_threads"]
        notes.append(
            f"onnxruntime {ort_meta['onnxruntime']} {', '.join(ort_meta['providers'])}, "
            f"intra-op {s['intra_op_num_threads']}, inter-op {s['inter_op_num_threads']}, "
            f"{s['execution_mode'].split('.')[-1]}, "
            f"{s['graph_optimization_level'].split('.')[-1]}; "
            f"process threads {t['before_sessions']} before the sessions "
            "(`import onnxruntime` starts one), "
            f"{t['while_timing']} while timing; CPU/wall per case "
            f"{min(ort_cpu)}–{max(ort_cpu)}. Its times include the Python call overhead of "
            "`session.run` (and numpy's Euler update in the flow pipeline)."
        )
        kinds = {
            k: ", ".join(
                f"{c.split('/')[1]} {fmt_time(ort.get(f'{c}_int8_{k}'))}" for c, _, _ in CASES
            )
            for k in ORT_INT8_KINDS
        }
        notes.append(
            "onnxruntime int8: its own QDQ models (`models/fixtures/qdq/<graph>_{u8,s8}.onnx`, "
            "quantize_static, per-channel int8 weights; u8 = uint8, s8 = int8 activations), "
            "the faster kind per case ("
            + (", ".join(sorted(int8_kinds)) or "none")
            + " in this run): "
            + "; ".join(f"{k}: {v}" for k, v in kinds.items())
            + "."
        )
        for kind, why in sorted(ort_meta.get("int8_skipped", {}).items()):
            notes.append(f"onnxruntime int8 {kind}: not timed, {why}.")
    else:
        notes.append("onnxruntime: not measured in this run (no venv or bench_ort.py failed).")
    rounds = len(args.criterion)
    if rounds > 1:
        notes.append(
            f"{rounds} rounds, each onnxruntime then ours; every time in the table is the "
            "smallest of the rounds' medians (criterion's for ours, tract and the interpreter), "
            "every peak the fastest sample of all rounds. Largest max/min over the rounds of "
            f"one case: onnxruntime {spread['onnxruntime']:.2f}, criterion (ours, tract, "
            f"interpreter) {spread['criterion']:.2f}."
        )
    per_round = []
    if rounds > 1 and ort_meta:
        for case, _, label in CASES:
            got = []
            for round_ort, root in zip(ort_by_round, args.criterion):
                ours = criterion_case(root, case, args.since)
                theirs = (round_ort or {"cases": {}})["cases"].get(case, {})
                if ours and theirs.get("median_ns"):
                    got.append(f"{theirs['median_ns'] / ours[0]:.2f}")
                else:
                    got.append("n/a")
            if any(g != "n/a" for g in got):
                per_round.append(f"{label.split(' (')[0]} {' / '.join(got)}")
    if per_round:
        notes.append(
            "onnxruntime f32 / ours (f32) within each round, the two medians of that round "
            "(the table's ratio pairs each side's fastest round): "
            + "; ".join(per_round)
            + "."
        )
    if not work:
        notes.append("No work file from the bench (BENCH_WORK_JSON): int8 % peak and Orin n/a.")
    shared = []
    if args.ours_cpu_per_wall is not None:
        notes.append(f"CPU/wall of the criterion runs (the lowest): {args.ours_cpu_per_wall}.")
        if args.ours_cpu_per_wall < 0.9:
            shared.append("criterion")
    if ort_cpu and min(ort_cpu) < 0.9:
        shared.append("onnxruntime")
    if shared:
        notes.append(
            "**Noisy run**: another process took this core during the "
            + " and the ".join(shared)
            + " timings (CPU/wall below 0.9); rerun on a quiet machine before quoting."
        )
    # On a virtual machine another guest can take the core's shared resources without this
    # guest's CPU/wall showing it; rounds of the same case that disagree are the sign.
    noisy = sorted(k for k, v in spread.items() if v > NOISY_SPREAD)
    if rounds > 1 and noisy:
        notes.append(
            "**Noisy host**: the rounds of one case differ by more than "
            f"{NOISY_SPREAD:.2f}× ("
            + ", ".join(f"{k} {spread[k]:.2f}×" for k in noisy)
            + "): other guests of the host slowed some rounds, which a VM's CPU/wall does not "
            "show. The ratios pair each side's fastest round; % of peak and the Orin column "
            "compare a case's fastest round with the probe's fastest sample and read low; "
            "rerun before quoting them."
        )
    if missing:
        notes.append("Not measured in this run: " + ", ".join(missing) + ".")
    if over_peak:
        notes.append("A case above 100 % of peak: a peak probe is wrong; check its assembly.")

    lines = ([args.context, ""] if args.context else []) + head + rows + [""]
    text = "\n".join(lines + [f"- {n}" for n in notes])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("# Bench report\n\n" + text + "\n")
    print(text)
    print(f"\nwrote {args.out}")
    return 0 if not missing else 1


if __name__ == "__main__":
    sys.exit(main())
