"""The hold latch: a world-frame point fixed when the gripper closes, which anchors the hold (see BVCFPolicy).

After a grasp, every visual quantity moves with the hand (the object
estimate, the features of the object in the jaws), so a servo on them has
no restoring force and drifts. The latch is memory derived from the policy's
own commands: the policy is *latched* from the step after it commanded the
gripper closed until it commands it open, and the latch point is the TCP
position at the first latched step. The steps latched so far are counted:
the policy waits ``hold_wait`` of them at the latch point, while the jaws
close, before it rises by its hold offset, as the expert waits out the
gripper's closing time before lifting. One rule, :func:`step_latch`, runs in
``act`` (from the policy's previous action) and fills training windows
(:func:`hold_latch`, from the executed actions of the recorded episode).
"""

from __future__ import annotations

import torch


def step_latch(latched: torch.Tensor, points: torch.Tensor, counts: torch.Tensor, previous_gripper: torch.Tensor,
               tcp_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step for a batch: (B,) latched, (B, 3) points, (B,) steps latched, (B,) the gripper commands given
    at the previous step (-1 closes), (B, 3) TCP positions now -> the new (latched, points, counts); points
    and counts are zero where not latched, the count is 1 at the first latched step."""
    now = previous_gripper < 0
    onset = now & ~latched
    points = torch.where(onset[:, None], tcp_positions, torch.where(now[:, None], points, torch.zeros_like(points)))
    counts = torch.where(now, counts + 1, torch.zeros_like(counts))
    return now, points, counts


def hold_latch(gripper_commands: torch.Tensor,
               tcp_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`step_latch` over one episode: gripper commands (T,) executed at each step and TCP positions
    (T, 3) seen at each step -> (latched (T,) bool, latch point (T, 3), steps latched (T,))."""
    latched = torch.zeros(1, dtype=torch.bool)
    point = torch.zeros(1, 3, dtype=tcp_positions.dtype)
    count = torch.zeros(1, dtype=torch.long)
    previous = torch.ones(1, dtype=gripper_commands.dtype)
    flags, points, counts = [], [], []
    for t in range(len(gripper_commands)):
        latched, point, count = step_latch(latched, point, count, previous, tcp_positions[t: t + 1])
        flags.append(latched)
        points.append(point)
        counts.append(count)
        previous = gripper_commands[t: t + 1]
    if not flags:
        return (torch.zeros(0, dtype=torch.bool), torch.zeros(0, 3, dtype=tcp_positions.dtype),
                torch.zeros(0, dtype=torch.long))
    return torch.cat(flags), torch.cat(points), torch.cat(counts)
