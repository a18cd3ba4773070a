"""The hold latch: a world-frame point fixed when the gripper closes, which anchors the hold (see BVCFPolicy).

After a grasp, every visual quantity moves with the hand (the object
estimate, the features of the object in the jaws), so a servo on them has
no restoring force and drifts. The latch is memory derived from the policy's
own commands: the policy is *latched* from the step after it commanded the
gripper closed until it commands it open, and the latch point is the TCP
position at the first latched step. The same rule fills training windows
(from the executed actions of the recorded episode) and runs in ``act``
(from the policy's previous action), so both see the same thing.
"""

from __future__ import annotations

import torch


def hold_latch(gripper_commands: torch.Tensor, tcp_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Over one episode: gripper commands (T,) executed at each step (-1 closes) and TCP positions (T, 3)
    seen at each step -> (latched (T,) bool, latch point (T, 3), zero where not latched)."""
    steps = len(gripper_commands)
    latched = torch.zeros(steps, dtype=torch.bool)
    if steps > 1:
        latched[1:] = gripper_commands[:-1] < 0
    points = torch.zeros(steps, 3, dtype=tcp_positions.dtype)
    current = torch.zeros(3, dtype=tcp_positions.dtype)
    for t in range(steps):
        if latched[t] and (t == 0 or not latched[t - 1]):
            current = tcp_positions[t]
        if latched[t]:
            points[t] = current
    return latched, points


def step_latch(latched: torch.Tensor, points: torch.Tensor, previous_gripper: torch.Tensor,
               tcp_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of :func:`hold_latch` for a batch: (B,) latched, (B, 3) points, (B,) the gripper commands
    given at the previous step, (B, 3) TCP positions now -> the new (latched, points)."""
    now = previous_gripper < 0
    onset = now & ~latched
    points = torch.where(onset[:, None], tcp_positions, torch.where(now[:, None], points, torch.zeros_like(points)))
    return now, points
