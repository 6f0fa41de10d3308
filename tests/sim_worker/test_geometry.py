"""World-frame clouds from real MuJoCo renders: known geometry lands where it is."""

import numpy as np
import pytest

import flowpolicy.sim_worker  # noqa: F401  (chooses the GL backend before mujoco is imported)
import mujoco

from flowpolicy.sim_worker.camera import CameraError, DepthCamera
from flowpolicy.sim_worker.pointcloud import pixel_rays

pytestmark = pytest.mark.unit

BOX_POS = np.array([0.2, -0.1, 0.1])
BOX_HALF = np.array([0.05, 0.08, 0.1])


def _look_at(pos, target):
    """MJCF xyaxes for a camera at pos looking at target (camera looks down its -z, y up)."""
    fwd = (target - pos) / np.linalg.norm(target - pos)
    x = np.cross(fwd, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(-fwd, x)
    return x, y


def _scene(roll_180: bool = False) -> tuple[mujoco.MjModel, mujoco.MjData]:
    pos = np.array([0.9, -0.8, 0.7])
    x, y = _look_at(pos, np.array([0.1, 0.0, 0.0]))
    if roll_180:                     # same camera turned upside down about its optical axis
        x, y = -x, -y
    xml = f"""
    <mujoco>
      <worldbody>
        <light pos="0 0 3" dir="0 0 -1"/>
        <geom name="table" type="plane" size="3 3 0.1"/>
        <geom name="box" type="box" size="{' '.join(map(str, BOX_HALF))}" pos="{' '.join(map(str, BOX_POS))}"/>
        <camera name="cam" fovy="50" pos="{' '.join(map(str, pos))}" xyaxes="{' '.join(map(str, [*x, *y]))}"/>
      </worldbody>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _box_distance(p):
    """Distance of points (M, 3) to the solid box (0 inside)."""
    q = np.abs(p - BOX_POS) - BOX_HALF
    return np.linalg.norm(np.maximum(q, 0), axis=1)


def _per_pixel(depth, model, data):
    """World point of every pixel (H, W, 3), background included."""
    rays = pixel_rays(*depth.shape, float(model.cam_fovy[0]))
    return (rays * depth[..., None]) @ data.cam_xmat[0].reshape(3, 3).T + data.cam_xpos[0]


def _render(roll_180=False):
    model, data = _scene(roll_180)
    with DepthCamera(model, data, "cam", 96) as cam:
        depth = cam.depth()
        return model, data, depth, cam.world_points(depth)


@pytest.fixture(scope="module")
def scene_cloud():
    return _render()


def test_table_at_z0_and_box_where_it_is(scene_cloud):
    *_, pts = scene_cloud
    on_box = _box_distance(pts) < 0.02
    table = pts[~on_box]
    assert len(table) > 3000 and on_box.sum() > 300
    assert np.abs(table[:, 2]).max() < 0.01                     # the plane lands at z = 0 within 1 cm
    box = pts[on_box & (pts[:, 2] > 0.01)]
    # the box's visible faces: its top at z = 0.2 and its extent in x / y, each within 2 cm
    assert abs(box[:, 2].max() - 0.2) < 0.02
    np.testing.assert_allclose(box[:, :2].max(0), (BOX_POS + BOX_HALF)[:2], atol=0.02)
    assert np.all(box[:, :2].min(0) > (BOX_POS - BOX_HALF)[:2] - 0.02)


def test_cloud_is_invariant_to_image_flips(scene_cloud):
    """Rolling the camera 180 degrees flips the image both ways; the world-frame cloud stays put."""
    model, data, depth, pts = scene_cloud
    model_r, data_r, depth_r, pts_r = _render(roll_180=True)
    assert np.mean(np.isclose(depth_r, depth[::-1, ::-1], atol=1e-3)) > 0.99
    assert abs(len(pts_r) - len(pts)) < 0.01 * len(pts)
    # point for point: pixel (v, u) of the rolled image sees what pixel (H-1-v, W-1-u) saw
    diff = _per_pixel(depth_r, model_r, data_r)[::-1, ::-1] - _per_pixel(depth, model, data)
    assert np.median(np.linalg.norm(diff, axis=2)) < 1e-3
    # and as sets: every rolled-camera point lies on the original cloud
    d = np.linalg.norm(pts_r[::5, None, :] - pts[None, :, :], axis=2).min(axis=1)
    assert np.percentile(d, 99) < 0.01


def test_unknown_camera_lists_the_cameras():
    model, data = _scene()
    with pytest.raises(CameraError, match="unknown camera 'top'; this scene has: cam"):
        DepthCamera(model, data, "top", 32)
