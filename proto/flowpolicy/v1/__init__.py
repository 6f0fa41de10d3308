"""Generated gRPC/protobuf code for the flowpolicy.v1 wire contract (policy.proto).

Regenerate with scripts/gen_proto.sh; tests/proto checks the committed files are up to date.
"""
