"""The observation pipeline on real Metaworld / Adroit renders, and its config."""

import dataclasses

import numpy as np
import pytest

from flowpolicy.sim_worker.envs import make_env
from flowpolicy.sim_worker.observation import ObsConfig, ObservationPipeline
from flowpolicy.sim_worker.pointcloud import crop


@pytest.fixture(scope="module")
def push():
    env = make_env("push")
    pipe = ObservationPipeline(env, ObsConfig.for_task("push"))
    env.reset(4)
    yield env, pipe
    pipe.close()
    env.close()


def test_metaworld_table_at_z0_and_the_puck_where_metaworld_puts_it(push):
    env, pipe = push
    depth = pipe.camera.depth()
    whole = pipe.camera.world_points(depth)
    x0, x1, y0, y1, z0, _ = pipe.config.crop
    over_table = whole[(whole[:, 0] > x0) & (whole[:, 0] < x1) & (whole[:, 1] > y0) & (whole[:, 1] < y1)]
    low = over_table[np.abs(over_table[:, 2]) < 0.03]
    assert abs(np.median(low[:, 2])) < 0.01               # the table top is the plane z = 0
    cloud = crop(whole, pipe.config.crop)
    assert z0 > 0.002 and cloud[:, 2].min() > z0           # the crop drops the table plane ...
    assert len(cloud) < 0.6 * len(over_table)             # ... which is most of what the camera sees there
    puck = env.env._get_pos_objects()[:3]                 # metaworld's own object position (its centre)
    near = cloud[(np.linalg.norm(cloud[:, :2] - puck[:2], axis=1) < 0.06) & (cloud[:, 2] > 0.005) & (cloud[:, 2] < 0.06)]
    assert len(near) > 20                                 # the puck's visible surface ...
    assert np.linalg.norm(near[:, :2].mean(0) - puck[:2]) < 0.02      # ... centred on it within 2 cm
    assert abs(near[:, 2].max() - 2 * puck[2]) < 0.02     # and as tall as twice its centre height


def test_observation_shapes_and_crop(push):
    env, pipe = push
    o = pipe.observe(keep_depth=True)
    assert o.points.shape == (512, 3) and o.points.dtype == np.float32
    assert o.agent_pos.shape == (9,) and o.depth.shape == (128, 128)
    assert o.n_cropped > 512
    lo, hi = np.array(pipe.config.crop[0::2]), np.array(pipe.config.crop[1::2])
    assert np.all((o.points > lo) & (o.points < hi))       # crop keeps only workspace points
    assert set(o.timings_ms) == {"render", "cloud", "crop", "fps"}
    # the hand is in the cloud: some points near the end effector
    assert np.linalg.norm(o.points - o.agent_pos[:3], axis=1).min() < 0.05


def test_adroit_pipeline():
    env = make_env("adroit-pen")
    pipe = ObservationPipeline(env, ObsConfig.for_task("adroit-pen"))
    try:
        env.reset(0)
        o = pipe.observe()
        assert o.points.shape == (512, 3) and o.agent_pos.shape == (24,)
        assert abs(np.median(o.points[o.points[:, 2] < 0.03][:, 2])) < 0.01   # the table top
        assert pipe.rgb(64).shape == (64, 64, 3)
    finally:
        pipe.close()
        env.close()


def test_config_round_trip_and_validation():
    c = ObsConfig.for_task("door-open", n_points=512)
    assert (c.camera, c.image_size, c.n_points, c.env_kind) == ("corner2", 128, 512, "metaworld")
    d = c.to_dict()
    assert d["frame"] == "world" and ObsConfig.from_dict(d) == c
    assert ObsConfig.for_task("adroit-door").image_size == 84
    with pytest.raises(ValueError, match="crop"):
        dataclasses.replace(c, crop=(0, -1, 0, 1, 0, 1))
    with pytest.raises(ValueError, match="n_points"):
        dataclasses.replace(c, n_points=0)
    with pytest.raises(ValueError, match="lack"):
        ObsConfig.from_dict({"camera": "corner2"})


def test_mismatches_name_the_field():
    c = ObsConfig.for_task("door-open")
    assert c.mismatches(c.to_dict()) == []
    assert c.mismatches({}) == []
    other = dataclasses.replace(c, image_size=84, camera="corner3").to_dict()
    found = c.mismatches(other)
    assert any(m.startswith("camera:") for m in found) and any(m.startswith("image_size:") for m in found)
    assert c.mismatches({"frame": "dp3"})[0].startswith("frame:")
    assert c.mismatches(dataclasses.replace(c, n_points=64).to_dict()) == []   # checked against the spec instead


def test_pipeline_refuses_other_env_kind():
    env = make_env("reach")
    try:
        with pytest.raises(ValueError, match="adroit"):
            ObservationPipeline(env, ObsConfig.for_task("adroit-door"))
    finally:
        env.close()


def test_another_camera_drops_the_position_override():
    c = ObsConfig.for_task("door-open")
    assert c.camera_pos == (0.6, 0.295, 0.8)
    assert c.with_overrides(camera="corner3").camera_pos is None
    assert c.with_overrides(camera="corner3", camera_pos=(1, 0, 1)).camera_pos == (1.0, 0.0, 1.0)
    assert c.with_overrides(image_size=84, n_points=None).camera_pos == c.camera_pos
