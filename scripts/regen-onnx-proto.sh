#!/usr/bin/env bash
# Regenerates the committed prost types from the vendored onnx.proto.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo run -q -p blind-compiler --example gen_onnx_proto
