#!/usr/bin/env bash
# The test command: the default suite (slow tests excluded; `bash scripts/test.sh -m slow` runs those).
# Installs what the tests need first, only what is missing (scripts/install.sh), and runs pytest in the
# environment it installed into: the active virtual environment, or the project's .venv.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
source scripts/python_env.sh
use_python_env
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec python -m pytest -q "$@"
