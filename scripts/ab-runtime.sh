#!/usr/bin/env bash
# A/B of two revisions in one process: each revision's `runtime/src` and the modules its own
# compiler generates from its `models/blind/*.onnx` are built into one binary
# (`scripts/ab_runtime/main.rs`), which times the encoder, the AR head and the flow sampler
# round by round, the side that goes first alternating. It runs twice, the revisions swapping
# sides (the two placements can read 1–2 % apart), and prints NEW against OLD as the
# geometric mean of the two runs' median per-round ratios. OLD = NEW compares a revision with a
# copy of itself: what the method reads where nothing changed.
#
#   RUSTFLAGS="-C target-cpu=native" bash scripts/ab-runtime.sh OLD NEW [ROUNDS]   # default 60
#
# Separate binaries timed one after the other on a shared VM differ by several percent with
# identical code; this resolves about 1 %. Each revision's compiler is built once in a git
# worktree (under target/ab-runtime, as everything this writes).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 2 ]; then
  sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
root=$(pwd)
for r in "$1" "$2"; do
  if ! git rev-parse -q --verify "$r^{commit}" >/dev/null; then
    echo "error: '$r' is not a revision of this repository" >&2
    exit 2
  fi
done
old=$(git rev-parse --short "$1^{commit}")
new=$(git rev-parse --short "$2^{commit}")
rounds=${3:-60}
work="$root/${CARGO_TARGET_DIR:-target}/ab-runtime"
mkdir -p "$work"

# $work/rev-R: the runtime of R as crate blind-runtime-R, and gen/: what R's compiler makes.
prepare() {
  local rev=$1 dir="$work/rev-$1"
  if [ -f "$dir/gen/flow_head.rs" ]; then return; fi
  echo "== $rev: runtime sources and generated models" >&2
  rm -rf "$dir" "$work/wt-$rev"
  mkdir -p "$dir/gen"
  # -m: today's mtimes, so that cargo rebuilds a crate whose sources changed.
  git archive "$rev" runtime/src | tar -x -m -C "$dir" --strip-components=1
  cat > "$dir/Cargo.toml" <<EOT
[package]
name = "blind-runtime-$rev"
version = "0.1.0"
edition = "2024"
[dependencies]
libm = { version = "0.2.16", default-features = false }
EOT
  git worktree prune
  git worktree add -q --detach "$work/wt-$rev" "$rev"
  (cd "$work/wt-$rev" && RUSTFLAGS="" CARGO_TARGET_DIR="$work/compiler" cargo run -q --release \
    -p blind-compiler -- compile models/blind/encoder.onnx models/blind/ar_head.onnx \
    models/blind/flow_head.onnx -o "$dir/gen" >&2)
  git worktree remove --force "$work/wt-$rev"
}

# Builds and runs the binary with revision $1 on side a and $2 on side b.
run() {
  local a=$1 b=$2 bin="$work/bin"
  rm -rf "$bin/src" "$bin/gen_a" "$bin/gen_b"
  mkdir -p "$bin/src"
  cp "$root/scripts/ab_runtime/main.rs" "$bin/src/main.rs"
  for side in a b; do
    local rev=$a
    [ $side = b ] && rev=$b
    cp -r "$work/rev-$rev/gen" "$bin/gen_$side"
    sed -i "s/^use blind_runtime as rt;/use blind_runtime_${side}_side as rt;/" "$bin/gen_$side"/*.rs
  done
  cat > "$bin/Cargo.toml" <<EOT
[package]
name = "ab-runtime"
version = "0.1.0"
edition = "2024"
[workspace]
[dependencies]
blind_runtime_a_side = { package = "blind-runtime-$a", path = "$work/rev-$a" }
blind_runtime_b_side = { package = "blind-runtime-$b", path = "$work/rev-$b" }
EOT
  (cd "$bin" && CARGO_TARGET_DIR="$work/bin-target" cargo build -q --release)
  "$work/bin-target/release/ab-runtime" "$rounds"
}

prepare "$old"
prepare "$new"
if [ "$old" = "$new" ]; then
  # Cargo links a package only once: NEW's side gets a copy under another name.
  new="$old-copy"
  rm -rf "$work/rev-$new"
  cp -r "$work/rev-$old" "$work/rev-$new"
  sed -i "s/^name = \"blind-runtime-$old\"/name = \"blind-runtime-$new\"/" "$work/rev-$new/Cargo.toml"
fi
echo "== a = $old, b = $new" >&2
r1=$(run "$old" "$new")
echo "$r1" >&2
echo "== a = $new, b = $old" >&2
r2=$(run "$new" "$old")
echo "$r2" >&2
# ratio_median is b / a: NEW / OLD in the first run, OLD / NEW in the second.
echo "$new against $old (geometric mean of both placements, median per-round ratio):"
paste <(echo "$r1") <(echo "$r2") | awk '{
  for (i = 1; i <= NF; i++) { if ($i == "ratio_median") { if (!m1) m1 = $(i + 1); else m2 = $(i + 1) } }
  r = sqrt(m1 / m2); printf "  %-12s %+.1f %%  (runs: %.3f, %.3f)\n", $1, (r - 1) * 100, m1, 1 / m2; m1 = ""; m2 = ""
}'
