#!/usr/bin/env bash
# The demo: serve the shipped door-open checkpoint, run simulated episodes against it, print the
# success rate and the Act latency, write a video of one episode, stop the server cleanly.
#
#   bash scripts/demo.sh                    # 10 episodes, video in out/demo/door-open.mp4
#   EPISODES=20 WORKERS=2 bash scripts/demo.sh
#
# Installs only what is missing first (scripts/install.sh --run): the Debian packages for headless rendering,
# torch's CPU wheel and the project, into the active virtual environment or the project's .venv.
set -euo pipefail
cd "$(dirname "$0")/.."

CKPT="${CKPT:-checkpoints/door-open.pt}"
TASK="${TASK:-door-open}"
EPISODES="${EPISODES:-10}"
WORKERS="${WORKERS:-1}"
OUT="${OUT:-out/demo}"
export GRPC_VERBOSITY="${GRPC_VERBOSITY:-ERROR}"   # no gRPC info lines in the demo output

say() { printf '\n== %s\n' "$*"; }

bash scripts/install.sh --run
source scripts/python_env.sh
use_python_env          # the environment install.sh installed into, first on PATH

[ -f "$CKPT" ] || { echo "demo: error: no checkpoint at $CKPT" >&2; exit 1; }
mkdir -p "$OUT"
READY="$OUT/fp-serve.ready.json"
rm -f "$READY"

# 3. The server, on a free port; it writes the ready file once every model is loaded and warmed up.
say "starting fp-serve on $CKPT"
fp-serve --ckpt "$CKPT" --port 0 --metrics-port 0 --ready-file "$READY" --log-level WARNING \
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
PORT=$(python -c "import json,sys; print(json.load(open(sys.argv[1]))['port'])" "$READY")
METRICS=$(python -c "import json,sys; print(json.load(open(sys.argv[1]))['metrics_port'])" "$READY")
echo "fp-serve ready on 127.0.0.1:$PORT (Prometheus metrics: http://127.0.0.1:$METRICS/metrics)"

# 4. Episodes on fresh evaluation layouts, one Act stream per worker; a video of the first episode.
say "sim_worker: $EPISODES $TASK episodes against the server"
sim_worker --task "$TASK" --server "127.0.0.1:$PORT" --episodes "$EPISODES" --workers "$WORKERS" \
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
[ "$VIRTUAL_ENV" = "$PWD/.venv" ] && echo "fp-serve, sim_worker, fp-train and the rest are in .venv/bin: source .venv/bin/activate"
exit 0
