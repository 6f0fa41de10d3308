"""FlowPolicy model server: gRPC servicer over a transport-agnostic engine with dynamic batching.

Modules: codec (the one mapping of flowpolicy.v1 messages to the engine's types), requests (those
types), engine (models, per-stream histories), batcher and tickets, models, errors, servicer (gRPC),
zenoh_transport, app (server assembly), auth, metrics, cli (fp-serve).
"""
