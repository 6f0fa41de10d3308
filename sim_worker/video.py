"""Episode videos a person can look at: the camera's RGB image with a top-down inset of the cloud.

Written with imageio: ``.mp4`` through its ffmpeg plugin (imageio-ffmpeg), ``.gif`` through Pillow; a
``.png`` is a contact sheet instead, one row per episode of SHEET_COLUMNS frames evenly spaced from
its first to its last (half size), to see many episodes at a glance.
"""

from __future__ import annotations

import numpy as np

from flowpolicy.sim_worker.observation import ObsConfig


def cloud_inset(points: np.ndarray, bounds, size: int) -> np.ndarray:
    """Top-down view (x right, y up) of points (N, 3) inside the crop box: (size, size, 3) uint8.

    Colour encodes height: blue at the bottom of the box, yellow at the top.
    """
    xmin, xmax, ymin, ymax, zmin, zmax = bounds
    img = np.full((size, size, 3), 24, dtype=np.uint8)
    if points is None or len(points) == 0:
        return img
    u = ((points[:, 0] - xmin) / (xmax - xmin) * (size - 1)).astype(int)
    v = ((ymax - points[:, 1]) / (ymax - ymin) * (size - 1)).astype(int)
    h = np.clip((points[:, 2] - zmin) / (zmax - zmin), 0, 1)
    ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
    order = np.argsort(h[ok])               # higher points drawn last, on top
    u, v, h = u[ok][order], v[ok][order], h[ok][order]
    colour = np.stack([255 * h, 200 * h + 55 * (1 - h), 255 * (1 - h)], axis=1).astype(np.uint8)
    for du in (0, 1):                       # 2x2 dots: single pixels vanish in a video
        for dv in (0, 1):
            img[np.minimum(v + dv, size - 1), np.minimum(u + du, size - 1)] = colour
    return img


SHEET_COLUMNS = 6


def contact_sheet(episodes: list[list[np.ndarray]], columns: int = SHEET_COLUMNS) -> np.ndarray:
    """Episodes of (H, W, 3) frames -> one (rows * H/2, columns * W/2, 3) image, a row per episode."""
    rows = []
    for frames in episodes:
        idx = np.linspace(0, len(frames) - 1, columns).round().astype(int)
        rows.append(np.concatenate([frames[i][::2, ::2] for i in idx], axis=1))
    return np.concatenate(rows, axis=0)


class Recorder:
    """Collects frames of the recorded episodes and writes them on ``close()``."""

    def __init__(self, path: str, obs: ObsConfig, size: int = 256, fps: int = 20):
        if not path.lower().endswith((".mp4", ".gif", ".png")):
            raise ValueError(f"--record needs a .mp4, .gif or .png path, got {path!r}")
        self.path, self.obs, self.size, self.fps = path, obs, size, fps
        self.frames: list[np.ndarray] = []
        self._starts: list[int] = []  # where each marked episode begins in `frames`

    def frame(self, pipeline, points: np.ndarray | None) -> None:
        rgb = pipeline.rgb(self.size)
        cam = pipeline.camera
        if cam.data.cam_xmat[cam.cam_id].reshape(3, 3)[2, 1] < 0:
            # the camera's image "up" points down in the world (Metaworld corner2): show it upright
            rgb = rgb[::-1, ::-1]
        rgb = np.ascontiguousarray(rgb)
        inset = cloud_inset(points, self.obs.crop, self.size // 3)
        rgb[4:4 + inset.shape[0], 4:4 + inset.shape[1]] = inset
        self.frames.append(rgb)

    def mark(self) -> int:
        """An episode begins here (a contact sheet's next row); drop_from(mark) forgets it."""
        self._starts.append(len(self.frames))
        return len(self.frames)

    def drop_from(self, mark: int) -> None:
        del self.frames[mark:]
        self._starts = [s for s in self._starts if s < mark]

    def close(self) -> None:
        if not self.frames:
            return
        import imageio.v2 as imageio

        if self.path.lower().endswith(".png"):
            bounds = [s for s in self._starts if s > 0]  # the first episode starts at frame 0
            episodes = [e for e in np.split(np.arange(len(self.frames)), bounds) if len(e)]
            imageio.imwrite(self.path, contact_sheet([[self.frames[i] for i in e] for e in episodes]))
        elif self.path.lower().endswith(".gif"):
            imageio.mimsave(self.path, self.frames, duration=1.0 / self.fps, loop=0)
        else:
            imageio.mimsave(self.path, self.frames, fps=self.fps, macro_block_size=1)
        self.frames = []
