#!/usr/bin/env bash
# The test command: the default suite (slow tests excluded; `bash scripts/test.sh -m slow` runs those).
# On a machine without the project's dependencies it first runs scripts/install.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! python -c "import flowpolicy.server.cli, flowpolicy.sim_worker.cli, pytest, hypothesis" 2>/dev/null \
   || ! command -v promtool >/dev/null; then
  bash scripts/install.sh
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec python -m pytest -q "$@"
