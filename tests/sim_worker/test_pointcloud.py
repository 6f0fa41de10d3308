"""Point-cloud maths: back-projection, crop, FPS (exact reference vs fpsample), padding."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flowpolicy.sim_worker.pointcloud import (
    covering_radius, crop, depth_to_world, fps_exact, fps_fast, pixel_rays, sample_points)

pytestmark = pytest.mark.unit


def test_flat_depth_backprojects_to_a_plane_with_the_right_extent():
    """A camera at height 2 looking straight down at a plane: z = 0 everywhere, and the footprint
    half-width is d * tan(fovy / 2) (pixel centres: the outermost ones sit half a pixel inside)."""
    h = w = 32
    rays = pixel_rays(h, w, 90.0)
    depth = np.full((h, w), 2.0, np.float32)
    # camera axes in world: x right = world x, y up = world y, looking down -z: identity rotation
    pts = depth_to_world(depth, rays, np.eye(3), np.array([0.0, 0.0, 2.0]))
    assert pts.shape == (h * w, 3)
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-6)
    half = 2.0 * math.tan(math.radians(45)) * (w - 1) / w
    assert pts[:, 0].max() == pytest.approx(half, rel=1e-5)
    # row 0 is the top of the image: +y in the camera frame
    assert pts[0, 1] == pytest.approx(half, rel=1e-5) and pts[-1, 1] == pytest.approx(-half, rel=1e-5)


def test_invalid_and_background_depth_is_dropped():
    rays = pixel_rays(4, 4, 60.0)
    depth = np.ones((4, 4), np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2] = 0.0, np.nan, 50.0
    assert len(depth_to_world(depth, rays, np.eye(3), np.zeros(3), max_depth=10.0)) == 13


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_crop_keeps_exactly_the_points_inside(seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    lo = rng.uniform(-1, 0, 3)
    hi = lo + rng.uniform(0.1, 1, 3)
    bounds = (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])
    kept = crop(pts, bounds)
    inside = np.all((pts > lo) & (pts < hi), axis=1)
    assert len(kept) == inside.sum()
    assert np.all((kept > lo) & (kept < hi))


def test_exact_fps_is_deterministic_and_spreads_out():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (2000, 3)).astype(np.float32)
    a, b = fps_exact(pts, 64), fps_exact(pts, 64)
    np.testing.assert_array_equal(a, b)
    assert a[0] == 0 and len(set(a.tolist())) == 64
    # each chosen point is the farthest from the ones before it: distances never increase
    d = [np.min(np.linalg.norm(pts[a[:i]] - pts[a[i]], axis=1)) for i in range(1, 64)]
    assert all(x >= y - 1e-6 for x, y in zip(d, d[1:]))


def test_fpsample_covers_as_well_as_exact_fps():
    """Covering radius (max distance of any point to its nearest sample) within 5% of exact FPS, on
    a real workspace-sized cloud: a table plane plus a few boxes."""
    rng = np.random.default_rng(1)
    table = np.c_[rng.uniform(-0.6, 0.6, 4000), rng.uniform(0.3, 1.0, 4000), np.zeros(4000)]
    box = np.c_[rng.uniform(-0.1, 0.1, 1500), rng.uniform(0.6, 0.7, 1500), rng.uniform(0, 0.3, 1500)]
    pts = np.concatenate([table, box]).astype(np.float32)
    r_exact = covering_radius(pts, pts[fps_exact(pts, 1024)])
    r_fast = covering_radius(pts, pts[fps_fast(pts, 1024)])
    assert r_fast <= 1.05 * r_exact
    assert len(set(fps_fast(pts, 1024).tolist())) == 1024


def test_sample_points_pads_by_duplicating_or_zeros():
    pts = np.arange(30, dtype=np.float32).reshape(10, 3) + 1
    dup = sample_points(pts, 25)
    assert dup.shape == (25, 3) and dup.dtype == np.float32
    np.testing.assert_array_equal(dup[:10], pts)
    assert {tuple(r) for r in dup} == {tuple(r) for r in pts}      # only copies of real points
    zero = sample_points(pts, 25, pad="zero")
    np.testing.assert_array_equal(zero[10:], 0)
    np.testing.assert_array_equal(sample_points(np.zeros((0, 3), np.float32), 8), np.zeros((8, 3)))
    assert sample_points(pts, 4, method="exact").shape == (4, 3)
    np.testing.assert_array_equal(sample_points(pts, 4, method="exact"), pts[fps_exact(pts, 4)])
