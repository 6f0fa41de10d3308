import dataclasses
import json

import pytest
import torch

from flowpolicy.policy.config import PRESETS, PolicyConfig, PolicySpec, make_config
from flowpolicy.policy.policy import Policy

pytestmark = pytest.mark.unit


def test_paper_preset_parameter_count_matches_reference():
    with torch.device("meta"):  # shapes only: no 1 GB of weights to initialise
        policy = Policy(make_config("paper", n_points=512, state_dim=9, action_dim=4))
    total = sum(p.numel() for p in policy.parameters())
    unet = sum(p.numel() for p in policy.unet.parameters())
    assert abs(total - 255.1e6) / 255.1e6 < 0.005
    assert abs(unet - 255.07e6) / 255.07e6 < 0.001
    assert sum(p.numel() for p in policy.encoder.points.parameters()) == 59072
    assert sum(p.numel() for p in policy.encoder.state.parameters()) == 4800


def test_executed_slice_matches_reference():
    spec = PolicySpec(n_points=512, state_dim=9, action_dim=4)  # horizon 4, n_obs 2, n_action 4
    assert spec.executed_steps == 3  # actions[:, 1:5] of a length-4 horizon
    assert PolicySpec(512, 9, 4, horizon=16, n_obs_steps=2, n_action_steps=8).executed_steps == 8


def test_config_json_round_trip():
    cfg = make_config("cpu-small", n_points=512, state_dim=9, action_dim=4, method="ddim", target="stopgrad")
    assert PolicyConfig.from_json(cfg.to_json()) == cfg


@pytest.mark.parametrize("kwargs, match", [
    ({"n_points": 0}, "n_points"),
    ({"n_obs_steps": 5}, "n_obs_steps"),
    ({"state_dim": 2.5}, "state_dim"),
])
def test_spec_validation(kwargs, match):
    base = {"n_points": 512, "state_dim": 9, "action_dim": 4}
    with pytest.raises(ValueError, match=match):
        PolicySpec(**{**base, **kwargs})


def test_unknown_preset_and_method_are_refused():
    with pytest.raises(ValueError, match="unknown preset"):
        make_config("huge", n_points=1, state_dim=1, action_dim=1)
    with pytest.raises(ValueError, match="method"):
        make_config("tiny", n_points=1, state_dim=1, action_dim=1, method="diffusion")
    with pytest.raises(ValueError, match="target"):
        make_config("tiny", n_points=1, state_dim=1, action_dim=1, target="slow")
    with pytest.raises(ValueError, match="delta_t"):
        make_config("tiny", n_points=1, state_dim=1, action_dim=1, delta_t=0.0)
    with pytest.raises(ValueError, match="prediction must be one of"):
        make_config("tiny", n_points=1, state_dim=1, action_dim=1, prediction="noise")
    with pytest.raises(ValueError, match="pair_limit must be one of"):
        make_config("tiny", n_points=1, state_dim=1, action_dim=1, pair_limit="data")


def test_configs_written_before_the_prediction_and_pair_limit_fields_read_as_the_reference():
    cfg = make_config("tiny", n_points=1, state_dim=1, action_dim=1, prediction="sample", pair_limit="segment")
    d = json.loads(cfg.to_json())
    cc = PolicyConfig.from_json(json.dumps(d)).consistency
    assert (cc.prediction, cc.pair_limit) == ("sample", "segment")
    del d["consistency"]["prediction"], d["consistency"]["pair_limit"]
    cc = PolicyConfig.from_json(json.dumps(d)).consistency
    assert (cc.prediction, cc.pair_limit) == ("velocity", "end")


@pytest.mark.parametrize("field, value, dp3s, bad, choices", [
    ("point_pooling", "max+mean", "max", "mean", "max, max\\+mean"),
    ("point_encoding", "fourier", "xyz", "sine", "xyz, fourier")])
def test_encoder_choices_are_checked_and_configs_written_before_them_read_as_dp3s(field, value, dp3s, bad, choices):
    with pytest.raises(ValueError, match=f"{field} must be one of {choices}"):
        make_config("tiny", n_points=1, state_dim=1, action_dim=1, **{field: bad})
    d = json.loads(make_config("tiny", n_points=1, state_dim=1, action_dim=1, **{field: value}).to_json())
    assert getattr(PolicyConfig.from_json(json.dumps(d)).network, field) == value
    del d["network"][field]
    assert getattr(PolicyConfig.from_json(json.dumps(d)).network, field) == dp3s


def test_fourier_octaves_are_checked_and_configs_written_before_them_read_as_six():
    with pytest.raises(ValueError, match="fourier_octaves must be a positive integer"):
        make_config("tiny", n_points=1, state_dim=1, action_dim=1, point_encoding="fourier", fourier_octaves=0)
    d = json.loads(make_config("tiny", n_points=1, state_dim=1, action_dim=1, point_encoding="fourier",
                               fourier_octaves=4).to_json())
    assert PolicyConfig.from_json(json.dumps(d)).network.fourier_octaves == 4
    del d["network"]["fourier_octaves"]
    assert PolicyConfig.from_json(json.dumps(d)).network.fourier_octaves == 6


@pytest.mark.parametrize("bad, message", [((0, 1), "3 distinct state dims"), ((0, 0, 1), "3 distinct state dims"),
                                          ((0, 1, -2), "3 distinct state dims"),
                                          ((7, 8, 9), "beyond the state's 9")])
def test_the_hand_frame_names_three_distinct_state_dims_and_configs_before_it_read_as_world(bad, message):
    with pytest.raises(ValueError, match=message):
        make_config("tiny", n_points=1, state_dim=9, action_dim=1, hand_xyz=bad)
    d = json.loads(make_config("tiny", n_points=1, state_dim=9, action_dim=1, hand_xyz=(0, 1, 2)).to_json())
    assert PolicyConfig.from_json(json.dumps(d)).network.hand_xyz == (0, 1, 2)
    del d["network"]["hand_xyz"]
    assert PolicyConfig.from_json(json.dumps(d)).network.hand_xyz == ()


def test_configs_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        PRESETS["paper"].kernel_size = 3
