"""The hold latch: a world-frame point fixed when the gripper closes, which anchors the hold (see BVCFPolicy).

After a grasp, every visual quantity moves with the hand (the object
estimate, the features of the object in the jaws), so a servo on them has
no restoring force and drifts. The latch is memory derived from the policy's
own commands: the policy is *latched* from the step after it commanded the
gripper closed until it commands it open, and the latch point is the TCP
position at the first latched step. One rule, :func:`step_latch`, runs in
``act`` (from the policy's previous action) and fills training windows
(:func:`hold_latch`, from the executed actions of the recorded episode).
"""

from __future__ import annotations

import torch


def step_latch(latched: torch.Tensor, points: torch.Tensor, previous_gripper: torch.Tensor,
               tcp_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One step for a batch: (B,) latched, (B, 3) points, (B,) the gripper commands given at the previous
    step (-1 closes), (B, 3) TCP positions now -> the new (latched, points), points zero where not latched."""
    now = previous_gripper < 0
    onset = now & ~latched
    points = torch.where(onset[:, None], tcp_positions, torch.where(now[:, None], points, torch.zeros_like(points)))
    return now, points


def hold_latch(gripper_commands: torch.Tensor, tcp_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`step_latch` over one episode: gripper commands (T,) executed at each step and TCP positions
    (T, 3) seen at each step -> (latched (T,) bool, latch point (T, 3))."""
    latched = torch.zeros(1, dtype=torch.bool)
    point = torch.zeros(1, 3, dtype=tcp_positions.dtype)
    previous = torch.ones(1, dtype=gripper_commands.dtype)
    flags, points = [], []
    for t in range(len(gripper_commands)):
        latched, point = step_latch(latched, point, previous, tcp_positions[t: t + 1])
        flags.append(latched)
        points.append(point)
        previous = gripper_commands[t: t + 1]
    if not flags:
        return torch.zeros(0, dtype=torch.bool), torch.zeros(0, 3, dtype=tcp_positions.dtype)
    return torch.cat(flags), torch.cat(points)
