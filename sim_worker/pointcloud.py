"""Point-cloud geometry: back-projection of metric depth to the world frame, workspace crop,
farthest point sampling (fast and exact) and padding to a fixed count. Pure numpy.

Camera convention (MuJoCo / OpenGL): the camera looks down its -z axis with +y up; pixel (v, u) is
row v from the top, column u from the left. For a depth image (H, W) in metres and vertical field of
view fovy, with f = 0.5 * H / tan(fovy / 2):
    x_cam = (u - (W-1)/2) * d / f ;  y_cam = -(v - (H-1)/2) * d / f ;  z_cam = -d
    p_world = R @ p_cam + t      with R = data.cam_xmat[cam].reshape(3, 3), t = data.cam_xpos[cam]
"""

from __future__ import annotations

import math

import fpsample
import numpy as np


def pixel_rays(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Camera-frame direction per pixel scaled so that z = -1: (H, W, 3) float32.

    Multiplying by the metric depth d gives the camera-frame point (depth is distance along -z).
    """
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    u = (np.arange(width, dtype=np.float64) - (width - 1) / 2.0) / f
    v = -(np.arange(height, dtype=np.float64) - (height - 1) / 2.0) / f
    rays = np.empty((height, width, 3), dtype=np.float32)
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = -1.0
    return rays


def depth_to_world(depth: np.ndarray, rays: np.ndarray, cam_xmat: np.ndarray, cam_xpos: np.ndarray,
                   max_depth: float | None = None) -> np.ndarray:
    """Back-project metric depth (H, W) to world-frame points (M, 3) float32.

    Pixels with depth <= 0, non-finite, or >= max_depth (background at the far plane) are dropped.
    """
    d = depth.reshape(-1)
    valid = np.isfinite(d) & (d > 0)
    if max_depth is not None:
        valid &= d < max_depth
    pts_cam = rays.reshape(-1, 3)[valid] * d[valid, None]
    rot = np.asarray(cam_xmat, dtype=np.float32).reshape(3, 3)
    # p_world = R @ p_cam + t, for all rows at once: p_cam @ R^T
    return pts_cam @ rot.T + np.asarray(cam_xpos, dtype=np.float32)


def crop(points: np.ndarray, bounds: tuple[float, float, float, float, float, float]) -> np.ndarray:
    """Keep the points inside the open box (xmin, xmax, ymin, ymax, zmin, zmax): (M, C) -> (K, C)."""
    xmin, xmax, ymin, ymax, zmin, zmax = bounds
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    keep = (x > xmin) & (x < xmax) & (y > ymin) & (y < ymax) & (z > zmin) & (z < zmax)
    return points[keep]


def fps_exact(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Exact farthest point sampling on xyz, deterministic from ``start``: indices (k,) int64.

    The reference for tests: O(M k), each step picks the point farthest from the chosen set
    (ties broken by the lowest index, as np.argmax does).
    """
    m = points.shape[0]
    if k > m:
        raise ValueError(f"cannot sample {k} points from {m}")
    xyz = points[:, :3].astype(np.float64)
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = start
    dist = np.sum((xyz - xyz[start]) ** 2, axis=1)
    for i in range(1, k):
        chosen[i] = int(np.argmax(dist))
        np.minimum(dist, np.sum((xyz - xyz[chosen[i]]) ** 2, axis=1), out=dist)
    return chosen


def fps_fast(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """fpsample's bucket FPS (QuickFPS, KD-tree height 5): same coverage as exact FPS, ~20x faster."""
    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    if k == xyz.shape[0]:
        return np.arange(k, dtype=np.int64)
    return np.asarray(fpsample.bucket_fps_kdline_sampling(xyz, k, h=5, start_idx=start), dtype=np.int64)


def covering_radius(points: np.ndarray, sample: np.ndarray, chunk: int = 4096) -> float:
    """max over points of the distance to the nearest sampled point (lower is better coverage)."""
    worst = 0.0
    s = sample[:, :3].astype(np.float64)
    for i in range(0, len(points), chunk):
        p = points[i:i + chunk, :3].astype(np.float64)
        d2 = np.sum(p * p, 1)[:, None] - 2 * p @ s.T + np.sum(s * s, 1)[None, :]
        worst = max(worst, float(np.sqrt(max(np.min(d2, axis=1).max(), 0.0))))
    return worst


def sample_points(points: np.ndarray, n: int, *, method: str = "fpsample", pad: str = "duplicate") -> np.ndarray:
    """Reduce or pad a cloud (M, C) to exactly (n, C) float32.

    M > n: farthest point sampling (``method`` "fpsample" or "exact", start index 0).
    M < n: pad with copies of the existing points (``pad="duplicate"``: a max-pooling encoder is
    unaffected by duplicates) or with zeros (``pad="zero"``, as the DP3 reference does). An empty
    cloud is always zero-padded.
    """
    m, c = points.shape
    if m == n:
        return points.astype(np.float32, copy=False)
    if m > n:
        idx = fps_fast(points, n) if method == "fpsample" else fps_exact(points, n)
        return points[idx].astype(np.float32, copy=False)
    out = np.zeros((n, c), dtype=np.float32)
    out[:m] = points
    if m > 0 and pad == "duplicate":
        out[m:] = points[np.arange(n - m) % m]
    return out
