#!/usr/bin/env bash
# One short call on a GPU machine: the CUDA figures for the paper-size network, JSON under $OUT (or ./out).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-out}"; mkdir -p "$out"
python -c "import flowpolicy" 2>/dev/null || pip install -q -e .
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
fp-bench gpu --json "$out/gpu.json"
fp-bench nfe --preset paper --device cuda --runs 50 --json "$out/nfe_cuda.json"
