"""Training-time augmentation of observation windows: one random horizontal shift of the whole scene.

Moving the point cloud and every world-frame position in the robot state by the same offset keeps the scene's
geometry, and end-effector-delta actions (Metaworld's: hand xyz deltas and the gripper) do not change under it,
so each training window also stands for layouts a few centimetres away that the demos did not visit. The
vertical axis is left alone: the table top is where objects rest, and the crop keeps it out of the cloud.
"""
from __future__ import annotations

import torch

XyzDims = tuple[tuple[int, int, int], ...]   # state dims holding the world-frame x, y, z of one point each


def check_state_xyz(state_xyz, state_dim: int) -> XyzDims:
    """-> state_xyz as a tuple of (x, y, z) dim triples, ValueError if one is not three distinct state dims."""
    out = tuple(tuple(int(i) for i in t) for t in state_xyz)
    for t in out:
        if len(t) != 3 or len(set(t)) != 3 or not all(0 <= i < state_dim for i in t):
            raise ValueError(f"state_xyz {list(map(list, out))}: each entry must be 3 distinct state dims "
                             f"below {state_dim}")
    return out


def shift_scene(points: torch.Tensor, agent_pos: torch.Tensor, max_shift: float, state_xyz: XyzDims,
                generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """points (B, To, N, 3), agent_pos (B, To, Ds) -> new tensors, each window moved by one offset drawn
    uniformly from [-max_shift, max_shift] metres on x and y (z unchanged), the same for all its frames."""
    b = points.shape[0]
    xy = (torch.rand(b, 2, generator=generator) * 2 - 1) * max_shift
    offset = torch.cat([xy, torch.zeros(b, 1)], dim=1).to(points.device, points.dtype)   # (B, 3)
    points = points + offset[:, None, None, :]
    agent_pos = agent_pos.clone()
    for dims in state_xyz:
        agent_pos[..., list(dims)] += offset[:, None, :].to(agent_pos.dtype)
    return points, agent_pos
