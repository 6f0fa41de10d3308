"""Simulation side of FlowPolicy serving: Metaworld / Adroit environments, the one observation
pipeline (depth -> world-frame point cloud -> crop -> FPS), expert demo collection, the episode
runner, and the ``sim_worker`` / ``fp-collect`` / ``fp-eval`` command lines.

Importing this package picks the headless GL backend (EGL, else OSMesa) before anything imports
mujoco; when neither works, the error surfaces (one line) as soon as something tries to render.
"""

from flowpolicy.sim_worker.gl import GLUnavailableError, ensure_gl

try:
    ensure_gl()
except GLUnavailableError:
    pass  # raised again by ensure_gl() where rendering is needed

__all__ = ["GLUnavailableError", "ensure_gl"]
