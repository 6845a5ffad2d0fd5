#!/usr/bin/env bash
# One-shot GPU check (one CUDA GPU, < 8 min): Triton renderer vs the PyTorch reference, spconv vs
# the torch sparse backend, bf16 vs fp32 VFM, then quick timings of bench/*.py. Writes one
# Markdown report (default gpu_check.md; also copied to $OUT/ when OUT is set) whose last line is
# "GPU CHECK: PASS" or "GPU CHECK: FAIL"; exit 0 on pass, 1 on a failure, 2 without CUDA.
#   bash scripts/gpu_check.sh [--out FILE] [--budget-s S] [--skip-bench] [--dry-run-cpu]
# See scripts/gpu_check.py for what each check compares and its tolerances.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY="${PYTHON:-.venv/bin/python}"
if [ ! -x "$PY" ]; then
  echo "gpu_check: $PY not found; create the venv first (make install-dev) or set PYTHON=..." >&2
  exit 2
fi
exec "$PY" scripts/gpu_check.py "$@"
