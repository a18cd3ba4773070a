"""Analytic UR5e forward kinematics from the DH table, batched in torch."""

from __future__ import annotations

import numpy as np
import torch

from .constants import DH


def _fixed_part(d: float, a: float, alpha: float) -> torch.Tensor:
    """Tz(d) Tx(a) Rx(alpha) of a DH link, (4, 4): the part that does not move with the joint."""
    ca, sa = float(np.cos(alpha)), float(np.sin(alpha))
    return torch.tensor([[1.0, 0.0, 0.0, a], [0.0, ca, -sa, 0.0], [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]],
                        dtype=torch.float64)


FIXED_PARTS = torch.stack([_fixed_part(row.d, row.a, row.alpha) for row in DH])
"""(6, 4, 4): each link's transform is Rz(theta) Tz(d) Tx(a) Rx(alpha), Rz commuting with Tz"""


def link_transforms(qpos: torch.Tensor) -> torch.Tensor:
    """Standard DH link transforms Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i) for joint angles (..., 6), all six
    at once: (..., 6, 4, 4)."""
    c, s = torch.cos(qpos), torch.sin(qpos)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rz = torch.stack([c, -s, zero, zero, s, c, zero, zero, zero, zero, one, zero, zero, zero, zero, one], -1)
    return rz.unflatten(-1, (4, 4)) @ FIXED_PARTS.to(qpos.device)


def forward_kinematics(qpos: torch.Tensor) -> torch.Tensor:
    """Base-to-flange transforms for joint angles of shape (..., 6); returns (..., 4, 4)."""
    qpos = torch.as_tensor(qpos, dtype=torch.float64)
    if qpos.shape[-1] != len(DH):
        raise ValueError(f"expected {len(DH)} joint angles in the last dimension, got shape {tuple(qpos.shape)}")
    links = link_transforms(qpos)
    pose = links[..., 0, :, :]
    for i in range(1, len(DH)):
        pose = pose @ links[..., i, :, :]
    return pose


def position_jacobian(qpos: torch.Tensor) -> torch.Tensor:
    """Geometric Jacobian of the flange position in the base frame, (..., 3, 6):
    column i is z_{i-1} x (p_flange - p_{i-1}) for the DH frames of the revolute joints."""
    qpos = torch.as_tensor(qpos, dtype=torch.float64)
    links = link_transforms(qpos)
    frames = [torch.eye(4, dtype=qpos.dtype).expand(*qpos.shape[:-1], 4, 4)]
    for i in range(len(DH)):
        frames.append(frames[-1] @ links[..., i, :, :])
    frames = torch.stack(frames[:-1], -3)  # (..., 6, 4, 4): the frame each joint turns about
    tip = frames[..., -1, :, :] @ links[..., -1, :, :]
    axes, origins = frames[..., :3, 2], frames[..., :3, 3]
    return torch.linalg.cross(axes, tip[..., None, :3, 3] - origins).transpose(-1, -2)
