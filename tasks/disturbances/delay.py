"""Control delay: a FIFO between the policy and the controller."""

from __future__ import annotations

from typing import Optional

import torch


class ActionDelay:
    """A FIFO that executes each action ``steps`` control steps after it was
    given; before the first one arrives the robot gets the ``hold`` action."""

    def __init__(self, steps: int):
        self.steps = int(steps)
        self.queue: list[torch.Tensor] = []

    def reset(self, env_idx: Optional[torch.Tensor], hold: torch.Tensor) -> None:
        """Forget the queued actions of the reset environments (all if None)."""
        if env_idx is None:
            self.queue = []
        for queued in self.queue:
            queued[env_idx] = hold[env_idx]

    def __call__(self, action: torch.Tensor, hold: torch.Tensor) -> torch.Tensor:
        if self.steps == 0:
            return action
        self.queue.append(action.clone())
        if len(self.queue) > self.steps:
            return self.queue.pop(0)
        return hold
