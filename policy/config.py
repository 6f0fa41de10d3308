"""Configuration of a FlowPolicy: frozen, validated dataclasses and named presets.

A `PolicyConfig` is everything needed to rebuild the network; it is stored as JSON inside every checkpoint.
Presets fix the network size; the observation/action spec comes from the data.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

# The network sees time scaled by this factor (reference FlowPolicy: `99 * t`), so flow time t in [0, 1]
# covers the same embedding range as the DDIM baseline's integer timesteps 0..99.
FLOW_TIME_SCALE = 99.0

METHODS = ("flowpolicy", "ddim")
TARGETS = ("live", "stopgrad", "ema")
# What the FlowPolicy network outputs: the velocity itself (reference code), or the clean action chunk x_1,
# from which the velocity of the straight path is (x_1_hat - x_t) / (1 - t) (as DP3's DDIM predicts the sample).
PREDICTIONS = ("velocity", "sample")
# How far the later time of a consistency pair, r = t + delta_t, may reach: the end of the flow, r <= 1
# (reference code: pairs late in the first segment reach into the second), or the end of t's own segment,
# r <= s (the paper's text: each segment's pairs stay inside it, and those that reach its end meet
# x_s = s x_1 + (1 - s) x_0 there, as the last segment's meet the data at r = 1).
PAIR_LIMITS = ("end", "segment")


def _positive(name: str, value: Any) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


@dataclass(frozen=True)
class PolicySpec:
    """Observation/action interface of a policy.

    The network predicts `horizon` actions from the last `n_obs_steps` observations. As in the reference
    code, the executed slice is actions[n_obs_steps - 1 : n_obs_steps - 1 + n_action_steps], clipped to the
    horizon: with horizon 4, n_obs_steps 2 and n_action_steps 4 that is 3 actions per call
    (`executed_steps`).
    """

    n_points: int
    state_dim: int
    action_dim: int
    horizon: int = 4
    n_obs_steps: int = 2
    n_action_steps: int = 4

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _positive(f.name, getattr(self, f.name))
        if self.n_obs_steps > self.horizon:
            raise ValueError(f"n_obs_steps ({self.n_obs_steps}) must be <= horizon ({self.horizon})")

    @property
    def executed_steps(self) -> int:
        start = self.n_obs_steps - 1
        return len(range(self.horizon)[start : start + self.n_action_steps])

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PolicySpec":
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})


POINT_POOLINGS = ("max", "max+mean")
POINT_ENCODINGS = ("xyz", "fourier")
POINT_FRAMES = ("world", "hand")   # fp-train --point-frame: NetworkConfig.hand_xyz empty, or the hand's dims


@dataclass(frozen=True)
class NetworkConfig:
    """DP3 encoder + Diffusion-Policy ConditionalUnet1D sizes."""

    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128
    point_dims: tuple[int, ...] = (64, 128, 256)  # per-point MLP widths, then pooled over the points
    point_out_dim: int = 64  # projection after the pooling (+ LayerNorm)
    state_dims: tuple[int, ...] = (64, 64)
    # "max": DP3's max-pool. "max+mean": the max- and the mean-pooled channels side by side (as DGCNN pools),
    # so that every point, not only each channel's maximum, shapes the condition and gets gradient.
    point_pooling: str = "max"
    # What the per-point MLP sees of each point: "xyz", DP3's; "fourier", xyz beside sin/cos(2^k pi xyz) for
    # k < fourier_octaves (encoder.py), so that a channel can respond to one place of the scene, not only to
    # an extreme of it (docs/training.md).
    point_encoding: str = "xyz"
    # With "fourier": the octaves k < fourier_octaves of sin/cos(2^k pi xyz) of the normalized points (each axis
    # [-1, 1] over the data's range); on Metaworld's clouds 6 reach wavelengths of 3.0 / 2.2 / 1.9 cm in x / y / z,
    # about a small object's size, and fewer give smoother features (docs/training.md).
    fourier_octaves: int = 6
    # Empty: the points in the world frame (DP3's). Three agent_pos dims holding the hand's world x, y, z: each
    # point taken relative to the hand before the normalizer, so that the encoder sees where things are from the
    # hand, which the demos show at every step of an approach, not only at ten object places (docs/training.md).
    hand_xyz: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "down_dims", tuple(self.down_dims))
        object.__setattr__(self, "hand_xyz", tuple(self.hand_xyz))
        object.__setattr__(self, "point_dims", tuple(self.point_dims))
        object.__setattr__(self, "state_dims", tuple(self.state_dims))
        for name in ("kernel_size", "n_groups", "time_embed_dim", "point_out_dim", "fourier_octaves"):
            _positive(name, getattr(self, name))
        for name in ("down_dims", "point_dims", "state_dims"):
            dims = getattr(self, name)
            if not dims:
                raise ValueError(f"{name} must not be empty")
            for d in dims:
                _positive(name, d)
        if self.point_pooling not in POINT_POOLINGS:
            raise ValueError(f"point_pooling must be one of {', '.join(POINT_POOLINGS)}, got {self.point_pooling!r}")
        if self.point_encoding not in POINT_ENCODINGS:
            raise ValueError(f"point_encoding must be one of {', '.join(POINT_ENCODINGS)}, "
                             f"got {self.point_encoding!r}")
        if self.hand_xyz and (len(self.hand_xyz) != 3 or len(set(self.hand_xyz)) != 3
                              or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0
                                         for i in self.hand_xyz)):
            raise ValueError(f"hand_xyz must be empty or 3 distinct state dims, got {list(self.hand_xyz)}")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {self.kernel_size}")
        bad = [d for d in self.down_dims if d % self.n_groups]
        if bad:
            raise ValueError(f"down_dims {self.down_dims} must be divisible by n_groups {self.n_groups}")

    @property
    def obs_feature_dim(self) -> int:
        return self.point_out_dim + self.state_dims[-1]


@dataclass(frozen=True)
class ConsistencyConfig:
    """Two-segment consistency flow matching (reference defaults)."""

    eps: float = 1e-2
    num_segments: int = 2
    boundary: float = 1.0
    delta_t: float = 1e-2
    alpha: float = 1e-5
    num_inference_steps: int = 1
    target: str = "live"  # live (reference code) | stopgrad (original CFM) | ema (paper text)
    prediction: str = "velocity"  # velocity (reference code) | sample (see PREDICTIONS)
    pair_limit: str = "end"  # end (reference code) | segment (paper text; see PAIR_LIMITS)

    def __post_init__(self) -> None:
        _positive("num_segments", self.num_segments)
        _positive("num_inference_steps", self.num_inference_steps)
        if not 0 < self.eps < 1:
            raise ValueError(f"eps must be in (0, 1), got {self.eps}")
        if not 0 < self.delta_t < 1:
            raise ValueError(f"delta_t must be in (0, 1), got {self.delta_t}")
        if self.alpha < 0:
            raise ValueError(f"alpha must be >= 0, got {self.alpha}")
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        if self.pair_limit not in PAIR_LIMITS:
            raise ValueError(f"pair_limit must be one of {PAIR_LIMITS}, got {self.pair_limit!r}")


@dataclass(frozen=True)
class DDIMConfig:
    """The DP3 baseline head: DDIM, predicting the clean sample."""

    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "sample"
    clip_sample: bool = True
    num_inference_steps: int = 10

    def __post_init__(self) -> None:
        _positive("num_train_timesteps", self.num_train_timesteps)
        _positive("num_inference_steps", self.num_inference_steps)
        if self.beta_schedule != "squaredcos_cap_v2":
            raise ValueError(f"only beta_schedule 'squaredcos_cap_v2' is supported, got {self.beta_schedule!r}")
        if self.prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"prediction_type must be 'sample' or 'epsilon', got {self.prediction_type!r}")
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError("num_inference_steps must be <= num_train_timesteps")


@dataclass(frozen=True)
class PolicyConfig:
    spec: PolicySpec
    network: NetworkConfig = field(default_factory=NetworkConfig)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    ddim: DDIMConfig = field(default_factory=DDIMConfig)
    method: str = "flowpolicy"
    preset: str = "custom"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        # each U-Net level halves the action sequence and the way up doubles it back: lengths must stay whole
        stride = 2 ** (len(self.network.down_dims) - 1)
        if self.spec.horizon % stride:
            nearest = stride * max(1, round(self.spec.horizon / stride))
            raise ValueError(f"horizon {self.spec.horizon} must be a multiple of {stride} for this network's "
                             f"{len(self.network.down_dims)} U-Net levels (e.g. {nearest})")
        if any(i >= self.spec.state_dim for i in self.network.hand_xyz):
            raise ValueError(f"hand_xyz {list(self.network.hand_xyz)} names a dim beyond the state's "
                             f"{self.spec.state_dim}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "PolicyConfig":
        d = json.loads(text)
        return cls(
            spec=PolicySpec.from_dict(d["spec"]),
            network=NetworkConfig(**d["network"]),
            consistency=ConsistencyConfig(**d["consistency"]),
            ddim=DDIMConfig(**d["ddim"]),
            method=d["method"],
            preset=d.get("preset", "custom"),
        )


PRESETS: dict[str, NetworkConfig] = {
    # The reference network exactly (~255M parameters).
    "paper": NetworkConfig(),
    # Trainable on a 2-core CPU in well under an hour (U-Net ~18M).
    "cpu-base": NetworkConfig(down_dims=(128, 256, 512)),
    # The CPU workhorse (U-Net ~5M): minutes per thousand steps.
    "cpu-small": NetworkConfig(down_dims=(64, 128, 256)),
    # For unit tests only.
    "tiny": NetworkConfig(
        down_dims=(16, 32), kernel_size=3, n_groups=4, time_embed_dim=16,
        point_dims=(16, 32), point_out_dim=16, state_dims=(16, 16),
    ),
}


@dataclass(frozen=True)
class Recipe:
    """The training settings that go with a preset: fp-train's defaults for it.

    Exactly one of `steps` and `epochs` is set. `delta_t` is FlowPolicy's consistency time gap (DDIM has no
    consistency pairs and ignores it).
    """

    batch_size: int
    lr: float
    warmup: int
    delta_t: float
    steps: int | None = None
    epochs: int | None = None

    def __post_init__(self) -> None:
        if (self.steps is None) == (self.epochs is None):
            raise ValueError("a recipe sets exactly one of steps and epochs")
        for name in ("batch_size", "steps", "epochs"):
            value = getattr(self, name)
            if value is not None:
                _positive(name, value)
        if not self.lr > 0 or self.warmup < 0:
            raise ValueError(f"lr must be > 0 and warmup >= 0, got {self.lr}, {self.warmup}")
        ConsistencyConfig(delta_t=self.delta_t)

    def to_dict(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


# The CPU presets train with the recipe of the results table (docs/RESULTS.md, docs/training.md: how each
# setting was chosen); `paper` keeps the reference code's, made for a GPU (3000 epochs, ~45k steps).
_CPU_RECIPE = Recipe(batch_size=64, lr=1e-3, warmup=200, delta_t=0.25, steps=2000)
RECIPES: dict[str, Recipe] = {
    "paper": Recipe(batch_size=128, lr=1e-4, warmup=500, delta_t=ConsistencyConfig.delta_t, epochs=3000),
    "cpu-base": _CPU_RECIPE,
    "cpu-small": _CPU_RECIPE,
    "tiny": _CPU_RECIPE,
}
DEFAULT_PRESET = "cpu-small"


def make_config(
    preset: str,
    *,
    n_points: int,
    state_dim: int,
    action_dim: int,
    method: str = "flowpolicy",
    horizon: int = 4,
    n_obs_steps: int = 2,
    n_action_steps: int = 4,
    target: str = "live",
    delta_t: float = ConsistencyConfig.delta_t,
    prediction: str = ConsistencyConfig.prediction,
    num_segments: int = ConsistencyConfig.num_segments,
    pair_limit: str = ConsistencyConfig.pair_limit,
    alpha: float = ConsistencyConfig.alpha,
    point_pooling: str = NetworkConfig.point_pooling,
    point_encoding: str = NetworkConfig.point_encoding,
    fourier_octaves: int = NetworkConfig.fourier_octaves,
    hand_xyz: tuple[int, ...] = NetworkConfig.hand_xyz,
) -> PolicyConfig:
    """A config from a named preset (its network with `point_pooling`, `point_encoding`, `fourier_octaves` and
    `hand_xyz`) and the data's observation/action sizes."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    spec = PolicySpec(n_points, state_dim, action_dim, horizon, n_obs_steps, n_action_steps)
    consistency = ConsistencyConfig(target=target, delta_t=delta_t, prediction=prediction, num_segments=num_segments,
                                    pair_limit=pair_limit, alpha=alpha)
    network = dataclasses.replace(PRESETS[preset], point_pooling=point_pooling, point_encoding=point_encoding,
                                  fourier_octaves=fourier_octaves, hand_xyz=hand_xyz)
    return PolicyConfig(spec=spec, network=network, consistency=consistency, method=method, preset=preset)
