"""FlowPolicy serving: one-step 3D point-cloud manipulation policies, trained and served over gRPC."""

__version__ = "0.1.0"
