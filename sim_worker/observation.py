"""The observation pipeline: the one implementation used by demo collection, fp-eval and sim_worker.

    env state -> metric depth (mujoco.Renderer) -> world-frame cloud (camera intrinsics + cam_xpos /
    cam_xmat) -> workspace crop (world coordinates) -> farthest point sampling to n_points (padding
    when fewer remain) -> Observation(points (N, 3) float32, agent_pos (Ds,) float32)

Its settings are an ``ObsConfig``; ``to_dict()`` is stored in every dataset's attrs and in a
checkpoint's ``obs_meta``, and ``mismatches()`` compares a live pipeline with what a model was
trained on before the first step.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from flowpolicy.sim_worker.pointcloud import crop, sample_points
from flowpolicy.sim_worker.tasks import Task, resolve_task

OBS_FORMAT = "flowpolicy-obs/1"


@dataclass(frozen=True)
class ObsConfig:
    env_kind: str                                   # "metaworld" | "adroit"
    camera: str                                     # MuJoCo camera name
    image_size: int                                 # depth image is image_size x image_size
    crop: tuple[float, float, float, float, float, float]  # world-frame box (xmin, xmax, ymin, ymax, zmin, zmax)
    n_points: int                                   # points per observation after FPS / padding
    camera_pos: tuple[float, float, float] | None = None  # camera position override (world, m)
    fps: str = "fpsample"                           # "fpsample" (fast) | "exact"
    pad: str = "duplicate"                          # "duplicate" | "zero" when fewer points remain

    def __post_init__(self):
        if self.env_kind not in ("metaworld", "adroit"):
            raise ValueError(f"env_kind must be metaworld or adroit, got {self.env_kind!r}")
        if not 8 <= int(self.image_size) <= 1024:
            raise ValueError(f"image_size must be in [8, 1024], got {self.image_size}")
        if int(self.n_points) < 1:
            raise ValueError(f"n_points must be >= 1, got {self.n_points}")
        if len(self.crop) != 6 or any(self.crop[2 * i] >= self.crop[2 * i + 1] for i in range(3)):
            raise ValueError(f"crop must be (xmin, xmax, ymin, ymax, zmin, zmax) with min < max, got {self.crop}")
        if self.fps not in ("fpsample", "exact"):
            raise ValueError(f"fps must be fpsample or exact, got {self.fps!r}")
        if self.pad not in ("duplicate", "zero"):
            raise ValueError(f"pad must be duplicate or zero, got {self.pad!r}")
        object.__setattr__(self, "crop", tuple(float(c) for c in self.crop))
        if self.camera_pos is not None:
            object.__setattr__(self, "camera_pos", tuple(float(c) for c in self.camera_pos))

    @classmethod
    def for_task(cls, task: str | Task, **overrides) -> "ObsConfig":
        """The family defaults of a task (camera, image size, crop, points), with overrides."""
        t = resolve_task(task) if isinstance(task, str) else task
        f = t.family
        return cls(f.name, f.camera, f.image_size, f.crop, f.n_points, f.camera_pos).with_overrides(**overrides)

    def with_overrides(self, **overrides) -> "ObsConfig":
        """A copy with the given (non-None) fields replaced. Choosing another camera without a
        position drops the position override, which belonged to the previous camera."""
        over = {k: v for k, v in overrides.items() if v is not None}
        if "camera" in over and over["camera"] != self.camera and "camera_pos" not in over:
            over["camera_pos"] = None
        return replace(self, **over)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["crop"] = list(self.crop)
        d["camera_pos"] = None if self.camera_pos is None else list(self.camera_pos)
        d["format"] = OBS_FORMAT
        d["frame"] = "world"
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ObsConfig":
        keys = {"env_kind", "camera", "image_size", "crop", "n_points", "camera_pos", "fps", "pad"}
        missing = {"env_kind", "camera", "image_size", "crop", "n_points"} - set(d)
        if missing:
            raise ValueError(f"observation settings lack {', '.join(sorted(missing))}")
        return cls(**{k: v for k, v in d.items() if k in keys})

    def mismatches(self, recorded: dict) -> list[str]:
        """Differences that change what the policy sees, versus settings recorded at training time.

        n_points is compared by the caller against the model's spec (the network is checked on that);
        fps and pad choose between equivalent samplers and are not compared.
        """
        out = []
        mine = self.to_dict()
        if recorded.get("frame", "world") != "world":
            out.append(f"frame: pipeline clouds are in the world frame, model trained on {recorded['frame']}-frame clouds")
        for key in ("env_kind", "camera", "image_size", "crop", "camera_pos"):
            if key not in recorded:
                continue
            a, b = mine[key], recorded[key]
            if isinstance(a, list) and b is not None:
                same = len(a) == len(b) and np.allclose(a, np.asarray(b, dtype=float), atol=1e-6)
            else:
                same = a == b
            if not same:
                out.append(f"{key}: pipeline {a}, model trained with {b}")
        return out


@dataclass
class Observation:
    points: np.ndarray        # (N, 3) float32 world frame
    agent_pos: np.ndarray     # (Ds,) float32
    n_cropped: int            # points left after the crop, before FPS / padding
    depth: np.ndarray | None = None   # (H, W) float32 metres, when asked for
    timings_ms: dict = field(default_factory=dict)  # stage -> ms: render, cloud, crop, fps


class ObservationPipeline:
    """Renders and processes observations of one env. ``close()`` releases the renderer."""

    def __init__(self, env, config: ObsConfig):
        import mujoco

        from flowpolicy.sim_worker.camera import DepthCamera

        if env.task.kind != config.env_kind:
            raise ValueError(f"observation settings are for {config.env_kind}, task {env.task.name} is {env.task.kind}")
        self.env, self.config = env, config
        if config.camera_pos is not None:
            cam_id = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, config.camera)
            if cam_id >= 0:
                env.model.cam_pos[cam_id] = config.camera_pos
                mujoco.mj_forward(env.model, env.data)  # recompute cam_xpos for the moved camera
        self.camera = DepthCamera(env.model, env.data, config.camera, config.image_size)

    def observe(self, *, keep_depth: bool = False) -> Observation:
        c = self.config
        t0 = time.perf_counter()
        depth = self.camera.depth()
        t1 = time.perf_counter()
        cloud = self.camera.world_points(depth)
        t2 = time.perf_counter()
        kept = crop(cloud, c.crop)
        t3 = time.perf_counter()
        points = sample_points(kept, c.n_points, method=c.fps, pad=c.pad)
        t4 = time.perf_counter()
        timings = {"render": (t1 - t0) * 1e3, "cloud": (t2 - t1) * 1e3, "crop": (t3 - t2) * 1e3, "fps": (t4 - t3) * 1e3}
        return Observation(points, self.env.agent_pos(), int(len(kept)), depth if keep_depth else None, timings)

    def rgb(self, size: int | None = None) -> np.ndarray:
        """RGB (H, W, 3) uint8 from the pipeline's camera (datasets, videos)."""
        return self.camera.rgb(size, size)

    def close(self) -> None:
        self.camera.close()
