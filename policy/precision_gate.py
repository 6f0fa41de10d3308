"""The accuracy gate a low-precision backend passes before it is served.

The candidate and the fp32 policy answer the same observations with the same noise; the gate passes when
the largest difference of any action, in normalized action units, is within the tolerance. Normalized
units are the policy's own: the action normalizer maps each action dimension's training range onto
[-1, 1], so a tolerance of 0.05 is 2.5% of every dimension's range, whatever its physical unit
(docs/serving.md, "Low precision", says what that is on Metaworld and Adroit and why it was chosen).

Observations come from a dataset of the task (training demos or fp-serve --record episodes), or, without
one, are drawn uniformly within the ranges the normalizers saw in training.

    result = check(fp32_run, lowp_run, policy, synthetic_observations(policy))
    result.passed, result.max_diff, result.line()

`fp32_run` / `lowp_run`: (B, To, N, 3), (B, To, Ds), (B, H, Da) float32 numpy -> (B, executed_steps, Da).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .policy import Policy

DEFAULT_TOLERANCE = 0.05
N_OBSERVATIONS = 32
SINGLE_CALLS = 4  # observations also answered one at a time: small batches may run another kernel
PARTIAL_BATCH = 3  # and as a batch of a size no runtime compiles statically (the dynamic batch axis)

RunFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class GateError(ValueError):
    """The gate's observations cannot be built (a dataset that does not fit the model); one line."""


@dataclass(frozen=True)
class Observations:
    points: np.ndarray     # (B, To, N, 3)
    agent_pos: np.ndarray  # (B, To, Ds)
    noise: np.ndarray      # (B, H, Da)
    source: str            # "synthetic" or the dataset's path


@dataclass(frozen=True)
class GateResult:
    passed: bool
    max_diff: float         # normalized action units
    max_diff_raw: float     # the action's own units
    tolerance: float
    n_observations: int
    source: str
    noise_spread: float     # for scale: median difference of fp32's own actions under two noise draws (normalized)

    def line(self) -> str:
        verdict = "within" if self.passed else "over"
        return (f"max action difference from fp32 {self.max_diff:.4f} (normalized units; {self.max_diff_raw:.4g} raw) "
                f"{verdict} tolerance {self.tolerance:g} on {self.n_observations} {self.source} observations "
                f"(fp32 under another noise draw differs by {self.noise_spread:.3f} at the median)")


def _noise(policy: Policy, n: int, rng: np.random.Generator) -> np.ndarray:
    s = policy.spec
    return rng.standard_normal((n, s.horizon, s.action_dim)).astype(np.float32)


def _range(normalizer) -> tuple[np.ndarray, np.ndarray]:
    return normalizer.data_min.detach().cpu().numpy(), normalizer.data_max.detach().cpu().numpy()


def synthetic_observations(policy: Policy, n: int = N_OBSERVATIONS, seed: int = 0) -> Observations:
    """n observations drawn uniformly within the normalizers' training ranges (points and states; with a hand
    frame the points' range is the hand-relative one, so they are placed around the drawn hand)."""
    s = policy.spec
    rng = np.random.default_rng(seed)
    (plo, phi), (slo, shi) = _range(policy.point_normalizer), _range(policy.state_normalizer)
    points = rng.uniform(plo, phi, (n, s.n_obs_steps, s.n_points, 3)).astype(np.float32)
    agent_pos = rng.uniform(slo, shi, (n, s.n_obs_steps, s.state_dim)).astype(np.float32)
    if hand := policy.config.network.hand_xyz:
        points += agent_pos[..., None, list(hand)]
    return Observations(points, agent_pos, _noise(policy, n, rng), "synthetic")


def dataset_observations(policy: Policy, path: str | Path, n: int = N_OBSERVATIONS, seed: int = 0) -> Observations:
    """n windows of To consecutive frames, spread over a DP3-format dataset (a zarr or a directory of them)."""
    from .dataset import DatasetError, read_dataset

    s = policy.spec
    try:
        data = read_dataset(path)
    except DatasetError as e:
        raise GateError(f"gate data: {e}") from None
    points, state = data.data["point_cloud"][..., :3], data.data["state"]
    if points.shape[1:] != (s.n_points, 3) or state.shape[1:] != (s.state_dim,):
        raise GateError(f"gate data {path}: frames of {points.shape[1]} points and {state.shape[1]} state dims, "
                        f"the model takes {s.n_points} and {s.state_dim}")
    starts = [i for sl in data.episode_slices() for i in range(sl.start, sl.stop - s.n_obs_steps + 1)]
    if not starts:
        raise GateError(f"gate data {path}: no episode has {s.n_obs_steps} frames")
    rng = np.random.default_rng(seed)
    picks = np.sort(rng.choice(starts, size=min(n, len(starts)), replace=False))
    window = np.arange(s.n_obs_steps)
    return Observations(points[picks[:, None] + window].astype(np.float32),
                        state[picks[:, None] + window].astype(np.float32),
                        _noise(policy, len(picks), rng), str(path))


def check(reference: RunFn, candidate: RunFn, policy: Policy, obs: Observations,
          tolerance: float = DEFAULT_TOLERANCE) -> GateResult:
    """Compares the candidate with fp32 on every observation as one batch, on the first few one by one, and on
    a small batch of them."""
    ref = reference(obs.points, obs.agent_pos, obs.noise)
    n = len(ref)
    parts = [slice(0, n), *(slice(i, i + 1) for i in range(min(SINGLE_CALLS, n))), slice(0, min(PARTIAL_BATCH, n))]
    raw = np.concatenate([np.abs(candidate(obs.points[sl], obs.agent_pos[sl], obs.noise[sl]) - ref[sl]).reshape(-1, ref.shape[-1])
                          for sl in parts])
    scale = np.abs(policy.action_normalizer.scale.detach().cpu().numpy())  # normalized = raw * scale + offset
    diff = float((raw * scale).max()) if np.isfinite(raw).all() else float("inf")
    other_noise = np.random.default_rng(1).standard_normal(obs.noise.shape).astype(np.float32)
    spread = float(np.median(np.abs(reference(obs.points, obs.agent_pos, other_noise) - ref) * scale))
    return GateResult(passed=diff <= tolerance, max_diff=diff, max_diff_raw=float(raw.max()), tolerance=tolerance,
                      n_observations=n, source=obs.source, noise_spread=spread)
