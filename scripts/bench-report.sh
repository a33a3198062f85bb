#!/usr/bin/env bash
# The bench report: onnxruntime (f32 and its own int8 models), then our criterion benches (f32
# and int8 modules, tract, the reference interpreter, the peak probes), in one run on this
# machine, then one table (stdout and target/bench/report.md).
#
#   bash scripts/bench-report.sh            # 2–4 min a round once built
#   bash scripts/bench-report.sh --quick    # arguments after the script go to criterion
#   BENCH_CPU=1 bash scripts/bench-report.sh   # pin both sides to core 1 (taskset)
#   BENCH_ROUNDS=3 bash scripts/bench-report.sh # 3 alternating rounds, the fastest of each case
#
# Without models/python/.venv the onnxruntime column says n/a.
set -euo pipefail
cd "$(dirname "$0")/.."

target="${CARGO_TARGET_DIR:-target}"
out="$target/bench"
mkdir -p "$out"
py=models/python/.venv/bin/python
pin=()
if [ -n "${BENCH_CPU:-}" ]; then pin=(taskset -c "$BENCH_CPU"); fi

t0=$(date +%s)
load0=$(cut -d' ' -f1-3 /proc/loadavg)

echo "== build (before any timing, so the compile does not run beside it)"
cargo bench --bench models --no-run -q

# BENCH_ROUNDS=N (default 1): N rounds of onnxruntime then ours; the report takes each case's
# smallest median over the rounds, so that a slow period of a shared host does not decide a
# ratio. Criterion's results of round r are kept in $out/criterion-r.
rounds="${BENCH_ROUNDS:-1}"
ort_files=()
crit_dirs=()
ours_cpu=""
TIMEFORMAT='%R %U %S'
for r in $(seq 1 "$rounds"); do
    echo "== round $r of $rounds: onnxruntime"
    ort_json="$out/ort-$r.json"
    rm -f "$ort_json"
    if [ -x "$py" ]; then
        "${pin[@]}" "$py" models/python/bench_ort.py --out "$ort_json" ||
            echo "bench_ort.py failed: onnxruntime column n/a"
    else
        echo "no $py: onnxruntime column n/a"
    fi
    ort_files+=("$ort_json")

    echo "== round $r of $rounds: ours (criterion)"
    # CPU over wall time of the criterion run (one thread): below 1 when others took this core.
    # BENCH_WORK_JSON: the bench writes each case's FLOPs and int8 GEMM ops there (int8
    # estimates).
    rm -f "$out/work.json"
    { time BENCH_WORK_JSON="$out/work.json" "${pin[@]}" cargo bench --bench models -q -- "$@" 2>&3; } \
        3>&2 2>"$out/criterion.time"
    read -r wall user sys <"$out/criterion.time"
    cpu=$(awk -v w="$wall" -v u="$user" -v s="$sys" 'BEGIN { printf "%.3f", (u + s) / w }')
    ours_cpu=$(awk -v a="${ours_cpu:-$cpu}" -v b="$cpu" 'BEGIN { print (b < a) ? b : a }')
    if [ "$rounds" -gt 1 ]; then
        rm -rf "$out/criterion-$r"
        cp -r "$target/criterion" "$out/criterion-$r"
        crit_dirs+=("$out/criterion-$r")
    else
        crit_dirs+=("$target/criterion")
    fi
done

t1=$(date +%s)
load1=$(cut -d' ' -f1-3 /proc/loadavg)
cpu=$(sed -n 's/^model name[[:space:]]*: //p' /proc/cpuinfo | head -1)
# What our code may use: the SIMD features it is compiled for (the peak probe enables its own).
# shellcheck disable=SC2086
simd=$(rustc --print cfg ${RUSTFLAGS:-} |
    sed -n 's/^target_feature="\(sse.*\|avx.*\|fma\|neon\)"$/\1/p' | paste -sd ' ')
context="$(date -u +%Y-%m-%dT%H:%MZ), ${cpu:-unknown CPU}, $(nproc) cores, $(rustc --version), \
our code compiled for: ${simd:-no SIMD}; pinned: ${BENCH_CPU:-no}; \
load average $load0 before, $load1 after; $((t1 - t0)) s for the run."

echo "== report"
py_report=python3
[ -x "$py" ] && py_report="$py"
"$py_report" scripts/bench_report.py --criterion "${crit_dirs[@]}" --ort "${ort_files[@]}" \
    --work "$out/work.json" --since "$t0" --out "$out/report.md" --context "$context" \
    --ours-cpu-per-wall "$ours_cpu"
