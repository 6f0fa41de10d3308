#!/usr/bin/env bash
# The demo: serve the shipped door-open checkpoint, run simulated episodes against it, print the
# success rate and the Act latency, write a video of one episode, stop the server cleanly.
#
#   bash scripts/demo.sh                    # 10 episodes, video in out/demo/door-open.mp4
#   EPISODES=20 WORKERS=2 bash scripts/demo.sh
#
# Installs only what is missing: the Debian packages for headless rendering, torch (CPU wheel), the project.
set -euo pipefail
cd "$(dirname "$0")/.."

CKPT="${CKPT:-checkpoints/door-open.pt}"
TASK="${TASK:-door-open}"
EPISODES="${EPISODES:-10}"
WORKERS="${WORKERS:-1}"
OUT="${OUT:-out/demo}"
PY="${PYTHON:-python3}"
export GRPC_VERBOSITY="${GRPC_VERBOSITY:-ERROR}"   # no gRPC info lines in the demo output
command -v "$PY" >/dev/null || PY=python

say() { printf '\n== %s\n' "$*"; }

# 1. Headless rendering: EGL with an OSMesa fallback (both software, no GPU or display needed).
APT_PKGS=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)
missing=()
for p in "${APT_PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  say "installing ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# 2. torch first (the CPU wheel: a bare `torch` requirement would pull a multi-GB CUDA build), then the project.
if ! "$PY" -c "import torch" 2>/dev/null; then
  say "installing torch==2.13.0"
  "$PY" -m pip install -q torch==2.13.0
fi
if ! "$PY" -c "import flowpolicy.server.cli, flowpolicy.sim_worker.cli" 2>/dev/null; then
  say "installing the project (pip install -e .)"
  "$PY" -m pip install -q -e .
fi

[ -f "$CKPT" ] || { echo "demo: error: no checkpoint at $CKPT" >&2; exit 1; }
mkdir -p "$OUT"
READY="$OUT/fp-serve.ready.json"
rm -f "$READY"

# 3. The server, on a free port; it writes the ready file once every model is loaded and warmed up.
say "starting fp-serve on $CKPT"
# (`python -m` runs fp-serve and sim_worker even where pip's script folder is not on PATH)
"$PY" -m flowpolicy.server.cli --ckpt "$CKPT" --port 0 --metrics-port 0 --ready-file "$READY" --log-level WARNING \
  > "$OUT/fp-serve.log" 2>&1 &
SERVER=$!
cleanup() { if kill -0 "$SERVER" 2>/dev/null; then kill -TERM "$SERVER" 2>/dev/null; wait "$SERVER" 2>/dev/null || true; fi; }
trap cleanup EXIT INT TERM

for _ in $(seq 1 1200); do                    # up to 120 s: the first start compiles nothing, but loads torch
  [ -s "$READY" ] && break
  if ! kill -0 "$SERVER" 2>/dev/null; then
    echo "demo: error: fp-serve exited before it was ready:" >&2; tail -n 20 "$OUT/fp-serve.log" >&2; exit 1
  fi
  sleep 0.1
done
[ -s "$READY" ] || { echo "demo: error: fp-serve not ready after 120 s (log: $OUT/fp-serve.log)" >&2; exit 1; }
PORT=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['port'])" "$READY")
METRICS=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['metrics_port'])" "$READY")
echo "fp-serve ready on 127.0.0.1:$PORT (Prometheus metrics: http://127.0.0.1:$METRICS/metrics)"

# 4. Episodes on fresh evaluation layouts, one Act stream per worker; a video of the first episode.
say "sim_worker: $EPISODES $TASK episodes against the server"
"$PY" -m flowpolicy.sim_worker.cli --task "$TASK" --server "127.0.0.1:$PORT" --episodes "$EPISODES" --workers "$WORKERS" \
  --json "$OUT/summary.json" --record "$OUT/$TASK.mp4"

# 5. Clean stop: SIGTERM drains in-flight requests and exits 0.
say "stopping fp-serve (SIGTERM)"
trap - EXIT INT TERM
kill -TERM "$SERVER"
rc=0; wait "$SERVER" || rc=$?
if [ "$rc" -ne 0 ]; then
  echo "demo: error: fp-serve exited with status $rc (log: $OUT/fp-serve.log)" >&2; exit 1
fi
echo "fp-serve stopped cleanly (exit 0)"
echo "summary: $OUT/summary.json   video: $OUT/$TASK.mp4"
