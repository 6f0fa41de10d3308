#!/usr/bin/env bash
# Installs what the project needs on a Debian-like machine, and only what is missing; a second run installs
# nothing. Python packages go into the active virtual/conda environment, or else into the project's own
# .venv (scripts/python_env.sh), never into a system Python.
#
#   bash scripts/install.sh          # everything the tests need: the project with its dev and lowp extras, a real
#                                    # Prometheus (promtool), the Node.js client's packages
#   bash scripts/install.sh --run    # what running needs: headless rendering libraries, torch, the project
#
# demo.sh runs it with --run, test.sh and .ci/run without; deploy/Dockerfile repeats its install steps
# (tests/deploy/test_dockerfile.py keeps them equal). Debian packages are installed as root or with sudo.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/python_env.sh

mode=test
[ "${1:-}" = "--run" ] && mode=run

ensure_debs libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6   # headless MuJoCo rendering (EGL, OSMesa fallback)
[ "$mode" = test ] && ensure_debs prometheus                 # a real Prometheus (and promtool) for the tests

use_python_env
# The tests need the low-precision backends (lowp) too; the image installs lowp without the dev tools.
extras=(); [ "$mode" = test ] && extras=(--extra dev --extra lowp)
if gaps=$(python scripts/check_install.py "${extras[@]}"); then
  echo "install: nothing to install into $FP_ENV_LINE ($("$FP_ENV_PYTHON" -V))"
else
  echo "install: torch and the project$([ "$mode" = test ] && echo ' with its dev and lowp extras') into $FP_ENV_LINE ($gaps)"
  # torch first, as the CPU wheel (a bare `torch` requirement pulls a multi-GB CUDA build); the project's own
  # requirement is a range this satisfies, and a torch already there is kept.
  if ! python -c "import torch" 2>/dev/null; then
    pip install -q torch==2.13.0
  fi
  if [ "$mode" = test ]; then
    pip install -q -e ".[dev,lowp]"
  else
    pip install -q -e .
  fi
fi

# Node.js client used by the any-language test.
if [ "$mode" = test ] && [ -f clients/node/package.json ] && command -v npm >/dev/null; then
  if [ ! -d clients/node/node_modules ] || [ clients/node/package-lock.json -nt clients/node/node_modules ]; then
    echo "install: the Node.js client's packages (npm ci)"
    (cd clients/node && npm ci --no-audit --no-fund --silent)
  fi
fi
