#!/usr/bin/env bash
# The checks that need a CUDA GPU (CI has none): the CUDA-graph path against the plain path, the benchmark on
# CUDA and the training-memory options there. Run from the repo root with a Python that has this package:
#   PYTHON=.venv/bin/python bash scripts/gpu_check.sh [out_dir]
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
OUT_DIR=${1:-gpu_check}
mkdir -p "$OUT_DIR"
"$PYTHON" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else "no CUDA device visible")'
"$PYTHON" -m pytest -q -rs tests/test_fast_paths.py -k cuda_graph 2>&1 | tee "$OUT_DIR/tests.log"
"$PYTHON" benchmarks/bench.py --device cuda --json "$OUT_DIR/bench.json" 2>&1 | tee "$OUT_DIR/bench.log"
"$PYTHON" benchmarks/bench.py --device cuda --memory-options --json "$OUT_DIR/memory.json" 2>&1 \
    | tee "$OUT_DIR/memory.log"
