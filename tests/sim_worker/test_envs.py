"""Environments: layouts are a function of the seed alone; demo and evaluation layouts differ;
Metaworld state is DP3's 9-D; executed actions are the clipped ones; Adroit through gymnasium."""

import numpy as np
import pytest

from flowpolicy.sim_worker.envs import make_env
from flowpolicy.sim_worker.seeding import layout_seed, parse_seeds


@pytest.fixture(scope="module")
def door():
    env = make_env("door-open")
    yield env
    env.close()


def test_same_seed_same_layout_different_seed_different(door):
    door.reset(11)
    a = door.layout()
    door.reset(12)
    b = door.layout()
    for _ in range(3):        # resets in between must not matter (metaworld's MT1 replays by count)
        door.reset(99)
    door.reset(11)
    np.testing.assert_array_equal(door.layout(), a)
    assert np.abs(a - b).max() > 1e-3


def test_a_fresh_env_gives_the_same_layout():
    other = make_env("door-open")
    try:
        other.reset(11)
        first = other.layout()
    finally:
        other.close()
    again = make_env("door-open")
    try:
        again.reset(5)
        again.reset(11)
        np.testing.assert_array_equal(again.layout(), first)
    finally:
        again.close()


def test_evaluation_layouts_are_not_demo_layouts(door):
    demo = {layout_seed(0, i, "demo") for i in range(30)}
    evals = {layout_seed(s, i, "eval") for s in (0, 1, 2) for i in range(20)}
    assert not demo & evals and len(evals) == 60
    demo_layouts = []
    for i in range(10):
        door.reset(layout_seed(0, i, "demo"))
        demo_layouts.append(door.layout())
    for s in (0, 1, 2):
        for i in range(5):
            door.reset(layout_seed(s, i, "eval"))
            dist = np.abs(np.array(demo_layouts) - door.layout()).max(axis=1)
            assert dist.min() > 1e-4
    assert layout_seed(3, 7) == layout_seed(3, 7, "eval") != layout_seed(7, 3)


def test_validation_layouts_are_neither_demo_nor_evaluation_layouts():
    demo = {layout_seed(0, i, "demo") for i in range(30)}
    evals = {layout_seed(s, i, "eval") for s in (0, 1, 2) for i in range(20)}
    val = {layout_seed(s, i, "validation") for s in (0, 1) for i in range(20)}
    assert len(val) == 40 and not val & demo and not val & evals
    with pytest.raises(ValueError, match="layouts must be one of"):
        layout_seed(0, 0, "test")


def test_agent_state_is_hand_and_both_fingers(door):
    door.reset(0)
    s = door.agent_pos()
    assert s.shape == (9,) and s.dtype == np.float32
    np.testing.assert_allclose(s[3:6], door.data.site("rightEndEffector").xpos, atol=1e-6)
    np.testing.assert_allclose(s[6:9], door.data.site("leftEndEffector").xpos, atol=1e-6)
    np.testing.assert_allclose(s[:3], door.full_state()[:3], atol=1e-6)
    assert door.full_state().shape == (39,)


def test_executed_action_is_the_clipped_expert_action(door):
    door.reset(3)
    saw_outside = False
    for _ in range(60):
        raw = door.expert_action()
        r = door.step(raw)
        np.testing.assert_array_equal(r.action, np.clip(raw, -1, 1).astype(np.float32))
        saw_outside |= bool(np.any(np.abs(raw) > 1))
    assert saw_outside, "the door-open expert is known to exceed [-1, 1] early in an episode"
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        door.step(np.zeros(3))


def test_adroit_door_layout_state_and_no_expert():
    env = make_env("adroit-door")
    try:
        env.reset(1)
        a = env.layout()
        env.reset(2)
        env.reset(1)
        np.testing.assert_array_equal(env.layout(), a)
        assert env.state_dim == 24 and env.action_dim == 28 and env.agent_pos().shape == (24,)
        r = env.step(np.full(28, 5.0))
        assert np.all(r.action == 1.0) and r.success in (True, False)
        with pytest.raises(NotImplementedError, match="DP3-format"):
            env.expert_action()
    finally:
        env.close()


def test_parse_seeds():
    assert parse_seeds("0,1,2") == [0, 1, 2]
    assert parse_seeds("3-5") == [3, 4, 5]
    with pytest.raises(ValueError, match="bad seed list"):
        parse_seeds("x")
    with pytest.raises(ValueError):
        parse_seeds("-1")
