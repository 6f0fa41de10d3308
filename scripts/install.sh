#!/usr/bin/env bash
# Installs everything the project and its tests need on a fresh Debian machine (run as root or with sudo).
# .ci/run runs this, deploy/Dockerfile repeats its steps (tests/deploy/test_dockerfile.py keeps them equal),
# and scripts/test.sh / scripts/demo.sh run it when something is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "$(id -u)" -ne 0 ]; then exec sudo -E bash "$0" "$@"; fi

export DEBIAN_FRONTEND=noninteractive
# Headless MuJoCo rendering (EGL, OSMesa fallback), and a real Prometheus (with promtool) for the tests.
apt-get update -qq
apt-get install -y -qq --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 prometheus >/dev/null

# torch first, from the local CPU wheel; the project's own requirement is a range this satisfies.
pip install -q torch==2.13.0
pip install -q -e ".[dev]"

# Node.js client used by the any-language test.
if [ -f clients/node/package.json ] && command -v npm >/dev/null; then
  (cd clients/node && npm ci --no-audit --no-fund --silent)
fi
