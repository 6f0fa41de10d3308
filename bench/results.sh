#!/usr/bin/env bash
# Runs whatever is missing of the declared results matrix (resumable) and rebuilds docs/RESULTS.md.
#   bash bench/results.sh                       # everything declared in bench/results_matrix.py
#   bash bench/results.sh --list                # what is done / pending
#   bash bench/results.sh --runs door-open/flowpolicy/s0 --no-train-after 18:00
set -euo pipefail
cd "$(dirname "$0")/.."
exec nice -n "${NICE:-10}" python -m flowpolicy.bench.results "$@"
