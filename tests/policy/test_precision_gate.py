"""The accuracy gate: observations within the training ranges or from a dataset, differences in normalized
action units, NaN and shape mismatches refused."""
import numpy as np
import pytest
import torch

from flowpolicy.policy.precision_gate import (DEFAULT_TOLERANCE, GateError, check, dataset_observations,
                                              synthetic_observations)
from tests.helpers import make_tiny_policy, make_toy_dataset

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def policy():
    return make_tiny_policy()


def _fixed(actions: np.ndarray):
    return lambda points, agent_pos, noise: actions[: len(points)]


def test_synthetic_observations_lie_within_the_training_ranges(policy):
    obs = synthetic_observations(policy, n=8)
    s = policy.spec
    assert obs.points.shape == (8, s.n_obs_steps, s.n_points, 3) and obs.points.dtype == np.float32
    assert obs.agent_pos.shape == (8, s.n_obs_steps, s.state_dim) and obs.noise.shape == (8, s.horizon, s.action_dim)
    lo, hi = policy.point_normalizer.data_min.numpy(), policy.point_normalizer.data_max.numpy()
    assert (obs.points >= lo - 1e-6).all() and (obs.points <= hi + 1e-6).all()
    assert obs.points.std() > 0.1  # spread over the range, not one point
    again = synthetic_observations(policy, n=8)
    np.testing.assert_array_equal(obs.points, again.points)  # seeded: every load gates on the same inputs


def test_with_a_hand_frame_synthetic_points_lie_within_the_range_around_the_drawn_hand():
    hand = make_tiny_policy(hand_xyz=(0, 1, 2))
    obs = synthetic_observations(hand, n=8)
    seen = hand.encoder_points(torch.from_numpy(obs.points), torch.from_numpy(obs.agent_pos))
    assert seen.abs().max() <= 1 + 1e-5 and seen.std() > 0.1


def test_differences_are_measured_in_normalized_action_units(policy):
    obs = synthetic_observations(policy, n=6)
    ref = np.zeros((6, policy.spec.executed_steps, policy.spec.action_dim), np.float32)
    scale = policy.action_normalizer.scale.numpy()
    off = ref.copy()
    off[..., 0] = 0.9 * DEFAULT_TOLERANCE / abs(scale[0])  # 90% of the tolerance in dimension 0's units
    result = check(_fixed(ref), _fixed(off), policy, obs)
    assert result.passed and result.max_diff == pytest.approx(0.9 * DEFAULT_TOLERANCE, rel=1e-4)
    assert result.max_diff_raw == pytest.approx(off[0, 0, 0], rel=1e-5) and result.n_observations == 6
    assert result.noise_spread == 0.0  # this fixed "policy" ignores its noise
    off[..., 0] *= 2
    failed = check(_fixed(ref), _fixed(off), policy, obs)
    assert not failed.passed and "over tolerance 0.05 on 6 synthetic observations" in failed.line()


@pytest.mark.parametrize("wrong_at", [1, 3])
def test_single_calls_and_small_batches_are_checked_too(policy, wrong_at):
    """A candidate right at full batch but wrong one at a time, or at a size between (another compiled model)."""
    obs = synthetic_observations(policy, n=6)
    ref = np.zeros((6, policy.spec.executed_steps, policy.spec.action_dim), np.float32)

    def wrong_at_size(points, agent_pos, noise):
        return ref[: len(points)] + (1.0 if len(points) == wrong_at else 0.0)
    assert not check(_fixed(ref), wrong_at_size, policy, obs).passed


def test_the_noise_spread_is_fp32s_own_difference_under_another_draw(policy):
    import torch

    def fp32(points, agent_pos, noise):
        with torch.inference_mode():
            return policy.predict_action(torch.from_numpy(points), torch.from_numpy(agent_pos),
                                         noise=torch.from_numpy(noise)).numpy()
    result = check(fp32, fp32, policy, synthetic_observations(policy, n=8))
    assert result.passed and result.max_diff < 1e-5 and result.noise_spread > 0.01  # batch size: float rounding only
    assert f"differs by {result.noise_spread:.3f} at the median" in result.line()


def test_nan_actions_fail_the_gate(policy):
    obs = synthetic_observations(policy, n=4)
    ref = np.zeros((4, policy.spec.executed_steps, policy.spec.action_dim), np.float32)
    bad = ref.copy()
    bad[1, 0, 2] = np.nan
    result = check(_fixed(ref), _fixed(bad), policy, obs)
    assert not result.passed and result.max_diff == float("inf")


def test_dataset_observations_are_consecutive_frames_of_one_episode(policy, tmp_path):
    path = make_toy_dataset(tmp_path / "d.zarr", episodes=3, length=10, n_points=64)
    obs = dataset_observations(policy, path, n=12)
    s = policy.spec
    assert obs.points.shape == (12, s.n_obs_steps, 64, 3) and obs.source == str(path)
    from flowpolicy.policy.dataset import read_dataset
    state = read_dataset(path).data["state"]
    for window in obs.agent_pos:  # each window is To consecutive rows of the dataset
        i = int(np.flatnonzero((state == window[0]).all(axis=1))[0])
        np.testing.assert_array_equal(window, state[i : i + s.n_obs_steps])
        assert i % 10 + s.n_obs_steps <= 10  # never across an episode boundary


def test_a_dataset_that_does_not_fit_the_model_is_one_line(policy, tmp_path):
    path = make_toy_dataset(tmp_path / "d.zarr", episodes=2, length=5, n_points=32)
    with pytest.raises(GateError, match="frames of 32 points and 9 state dims, the model takes 64 and 9"):
        dataset_observations(policy, path)
    with pytest.raises(GateError, match="gate data: .*no such dataset"):
        dataset_observations(policy, tmp_path / "missing.zarr")
