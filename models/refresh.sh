#!/usr/bin/env bash
# Regenerates everything that depends on the trained weights, in order, after
# `train.py` has written models/training/blind_weights.pt:
#
#   1. models/blind, models/fixtures/{legacy17,dynamo23} and their goldens (export.py);
#   2. models/fixtures/qdq, onnxruntime's own quantisation of the new graphs (quantize_qdq.py);
#   3. data/calib, the int8 calibration sets (blindc calib-set on data/eval), which follow
#      the encoder's tokens.
#
# Run from anywhere; arguments go to export.py (e.g. `--weights random`). Needs the virtual
# environment of models/README.md. Every step is deterministic: a rerun changes no file.
set -euo pipefail
cd "$(dirname "$0")/.."

py=models/python/.venv/bin/python
if [[ ! -x $py ]]; then
    echo "refresh.sh: $py not found; make the virtual environment first (models/README.md)" >&2
    exit 1
fi

echo "== export.py (ONNX graphs and goldens)"
"$py" models/python/export.py "$@"
echo "== quantize_qdq.py (onnxruntime-quantised fixtures)"
"$py" models/python/quantize_qdq.py
echo "== blindc calib-set (data/calib)"
cargo run -q --release -p blind-compiler --bin blindc -- calib-set \
    --encoder models/blind/encoder.onnx \
    --ar-head models/blind/ar_head.onnx \
    --flow-head models/blind/flow_head.onnx \
    --histories data/eval/*.npz -o data/calib
echo "done; \`git status models data/calib\` shows what changed"
