#!/usr/bin/env bash
# Regenerate the committed Python code for proto/flowpolicy/v1/policy.proto.
# -Iproto makes the import path flowpolicy.v1 (the installed subpackage), so the generated
# _pb2_grpc.py imports `from flowpolicy.v1 import policy_pb2`.
# Usage: scripts/gen_proto.sh [OUT_DIR]   (default: proto/, i.e. in place)
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-proto}"
mkdir -p "$out"
python -m grpc_tools.protoc -Iproto \
  --python_out="$out" --pyi_out="$out" --grpc_python_out="$out" \
  proto/flowpolicy/v1/policy.proto
