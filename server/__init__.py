"""FlowPolicy model server: gRPC servicer over a transport-agnostic engine with dynamic batching.

Modules: codec (flowpolicy.v1 <-> numpy), engine (models, per-stream histories), batcher, models,
servicer (gRPC), app (server assembly), auth, metrics, cli (fp-serve).
"""
