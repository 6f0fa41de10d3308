"""A MuJoCo camera that renders metric depth (and RGB for videos) headless.

Depth comes from ``mujoco.Renderer`` with depth rendering enabled: metres along the camera axis
already (MuJoCo 3.3 renders reverse-Z internally, so the classic z-buffer linearisation would be wrong;
``env.render()`` depth is a conventional z-buffer and is avoided for that reason).
"""

from __future__ import annotations

import numpy as np

# The package __init__ has already chosen MUJOCO_GL (it must happen before mujoco is imported).
import mujoco

from flowpolicy.sim_worker.gl import EGL_PACKAGES, OSMESA_PACKAGES, GLUnavailableError, ensure_gl
from flowpolicy.sim_worker.pointcloud import depth_to_world, pixel_rays


class CameraError(ValueError):
    """Unknown camera name; str() lists the cameras of the model."""


def camera_names(model: "mujoco.MjModel") -> list[str]:
    return [model.camera(i).name for i in range(model.ncam)]


class DepthCamera:
    """Renders one named camera of (model, data): depth (H, W) float32 metres, world points (M, 3).

    ``close()`` releases the GL context explicitly (EGL complains from ``__del__`` otherwise).
    """

    def __init__(self, model: "mujoco.MjModel", data: "mujoco.MjData", camera: str, height: int, width: int | None = None):
        ensure_gl()
        width = height if width is None else width
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise CameraError(f"unknown camera {camera!r}; this scene has: {', '.join(camera_names(model))}")
        # The offscreen framebuffer must hold the image; grow it when a caller asks for more.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.model, self.data = model, data
        self.camera, self.cam_id = camera, cam_id
        self.height, self.width = height, width
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except mujoco.FatalError as e:
            raise GLUnavailableError(
                f"MuJoCo cannot create an OpenGL context ({str(e).splitlines()[0]}); headless rendering needs "
                f"the Debian packages {EGL_PACKAGES} (EGL) or {OSMESA_PACKAGES} (OSMesa)") from None
        self._renderer.enable_depth_rendering()
        self._rays = pixel_rays(height, width, float(model.cam_fovy[cam_id]))
        # Background pixels sit at the far clipping plane; anything at >= 99% of it is not a surface.
        self._max_depth = 0.99 * float(model.vis.map.zfar * model.stat.extent)
        self._rgb: mujoco.Renderer | None = None

    def depth(self) -> np.ndarray:
        """Metric depth (H, W) float32 of the current data state."""
        self._renderer.update_scene(self.data, camera=self.cam_id)
        return self._renderer.render()

    def world_points(self, depth: np.ndarray) -> np.ndarray:
        """Back-project depth (H, W) with the camera's current pose: (M, 3) float32 world frame."""
        return depth_to_world(depth, self._rays, self.data.cam_xmat[self.cam_id],
                              self.data.cam_xpos[self.cam_id], self._max_depth)

    def rgb(self, height: int | None = None, width: int | None = None) -> np.ndarray:
        """RGB image (H, W, 3) uint8 from the same camera (for datasets and videos), no shadows."""
        h = height or self.height
        w = width or self.width
        if self._rgb is None or (self._rgb.height, self._rgb.width) != (h, w):
            if self._rgb is not None:
                self._rgb.close()
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, w)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, h)
            self._rgb = mujoco.Renderer(self.model, h, w)
            # Shadows and reflections make an RGB frame ~8x slower on llvmpipe (100 ms vs 12 ms at
            # 256x256) and add nothing a person checking a rollout needs.
            self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._rgb.update_scene(self.data, camera=self.cam_id)
        return self._rgb.render()

    def close(self) -> None:
        for r in (self._renderer, self._rgb):
            if r is not None:
                r.close()
        self._rgb = None

    def __enter__(self) -> "DepthCamera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
