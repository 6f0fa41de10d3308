#!/usr/bin/env bash
# The test command: the default suite (slow tests excluded; run them with `-m slow`).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec python -m pytest -q "$@"
