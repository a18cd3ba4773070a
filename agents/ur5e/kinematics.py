"""Analytic UR5e forward kinematics from the DH table, batched in torch."""

from __future__ import annotations

import numpy as np
import torch

from .constants import DH


def dh_transform(theta: torch.Tensor, d: float, a: float, alpha: float) -> torch.Tensor:
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha), shape (..., 4, 4)."""
    ct, st = torch.cos(theta), torch.sin(theta)
    ca, sa = float(np.cos(alpha)), float(np.sin(alpha))
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    rows = [
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [zero, zero + sa, zero + ca, zero + d],
        [zero, zero, zero, one],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def forward_kinematics(qpos: torch.Tensor) -> torch.Tensor:
    """Base-to-flange transforms for joint angles of shape (..., 6); returns (..., 4, 4)."""
    qpos = torch.as_tensor(qpos, dtype=torch.float64)
    if qpos.shape[-1] != len(DH):
        raise ValueError(f"expected {len(DH)} joint angles in the last dimension, got shape {tuple(qpos.shape)}")
    pose = torch.eye(4, dtype=qpos.dtype).expand(*qpos.shape[:-1], 4, 4)
    for i, row in enumerate(DH):
        pose = pose @ dh_transform(qpos[..., i], row.d, row.a, row.alpha)
    return pose


def position_jacobian(qpos: torch.Tensor) -> torch.Tensor:
    """Geometric Jacobian of the flange position in the base frame, (..., 3, 6):
    column i is z_{i-1} x (p_flange - p_{i-1}) for the DH frames of the revolute joints."""
    qpos = torch.as_tensor(qpos, dtype=torch.float64)
    pose = torch.eye(4, dtype=qpos.dtype).expand(*qpos.shape[:-1], 4, 4)
    frames = []
    for i, row in enumerate(DH):
        frames.append(pose)
        pose = pose @ dh_transform(qpos[..., i], row.d, row.a, row.alpha)
    tip = pose[..., :3, 3]
    return torch.stack([torch.linalg.cross(f[..., :3, 2], tip - f[..., :3, 3]) for f in frames], dim=-1)
