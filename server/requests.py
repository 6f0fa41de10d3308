"""The engine's own request and result types, and which served model a request addresses.

Transports never hand the engine a wire message: the codec turns an ActRequest into an `ActInput`
and an `ActResult` back into an ActResponse, so the engine and batcher know no grpc or protobuf.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flowpolicy.server.errors import InvalidArgument, NotFound, clip


class ObsSpec(Protocol):
    """What decoding needs from a model's spec (flowpolicy.policy.config.PolicySpec has both)."""

    n_points: int
    state_dim: int


@dataclass(frozen=True)
class ActInput:
    """One validated Act request: points (N, 3) and agent_pos (Ds,) float32, read-only views (None for
    an episode end). version: the version a NAME@VERSION request pins for the episode it starts."""

    request_id: str
    model: str
    points: np.ndarray | None
    agent_pos: np.ndarray | None
    reset: bool
    timeout_s: float | None
    noise_seed: int | None
    observe_only: bool = False
    version: str | None = None
    episode_end: bool = False
    success: bool | None = None  # an episode end's outcome (None: the client does not know)


@dataclass(frozen=True)
class ActResult:
    """A computed action chunk and how it was computed."""

    request_id: str
    model: str
    version: str
    actions: np.ndarray  # (executed_steps, Da) float32
    queue_wait_s: float
    compute_s: float
    server_s: float
    batch_size: int
    history_reset: bool
    observe_only: bool = False

    @property
    def latency_s(self) -> float | None:
        """What the request-duration histogram records: observe-only frames cost no inference and
        would drag the latency quantiles towards zero, so they are counted but not timed."""
        return None if self.observe_only else self.server_s


def resolve_model(name: str, specs: Mapping[str, ObsSpec]) -> str:
    """The served model a request addresses: its name, or the only model when name is empty."""
    if "@" in name:
        raise InvalidArgument("model", "NAME or NAME@VERSION", repr(clip(name)))
    if name:
        if name not in specs:
            raise NotFound(f"model: no model named {clip(name)!r}; served: {', '.join(sorted(specs))}")
        return name
    if len(specs) == 1:
        return next(iter(specs))
    raise InvalidArgument("model", f"one of {', '.join(sorted(specs))} (several models are served)", "empty")


def split_version(model: str) -> tuple[str, str | None]:
    """ActRequest.model 'NAME' or 'NAME@VERSION' -> (NAME, VERSION or None)."""
    name, at, version = model.partition("@")
    if at and not version:
        raise InvalidArgument("model", "NAME or NAME@VERSION", repr(clip(model)))
    return name, version or None


def model_label(name: str, specs: Mapping[str, ObsSpec]) -> str | None:
    """The served model a request addresses, if any, as a metric label (never an arbitrary client string)."""
    name = name.partition("@")[0]
    if name in specs:
        return name
    if not name and len(specs) == 1:
        return next(iter(specs))
    return None
