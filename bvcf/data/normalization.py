"""Observation normalisation from the demonstrations' statistics, kept in the checkpoint.

Joint angles (rad), velocities (rad/s), the TCP position (m) and wrist
forces (N) differ by orders of magnitude; a network fed them raw spends its
first layers rescaling. :class:`ObservationNormalizer` holds each key's mean
and standard deviation as buffers (so they travel in ``state_dict``), set
once by :meth:`fit` from the training steps, and maps a value to
(value - mean) / std. Before ``fit`` it is the identity.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

from bvcf.envs import PROPRIO_SIZES

MIN_STD = 1e-3
"""a dimension that never varies in the data (a fixed quaternion component) is scaled by this, not by 0"""


class ObservationNormalizer(nn.Module):
    def __init__(self, keys: tuple[str, ...] = tuple(PROPRIO_SIZES)):
        super().__init__()
        self.keys = tuple(keys)
        for key in self.keys:
            self.register_buffer(f"{key}_mean", torch.zeros(PROPRIO_SIZES[key]))
            self.register_buffer(f"{key}_std", torch.ones(PROPRIO_SIZES[key]))

    @torch.no_grad()
    def fit(self, observation: TensorDict) -> None:
        """Set the statistics from a flat (N,) TensorDict of observations."""
        for key in self.keys:
            values = observation[key].reshape(-1, PROPRIO_SIZES[key]).float()
            getattr(self, f"{key}_mean").copy_(values.mean(0))
            getattr(self, f"{key}_std").copy_(values.std(0).clamp(min=MIN_STD))

    def forward(self, key: str, value: torch.Tensor) -> torch.Tensor:
        return (value.float() - getattr(self, f"{key}_mean")) / getattr(self, f"{key}_std")

    def cat(self, obs: TensorDict, keys: tuple[str, ...]) -> torch.Tensor:
        """The normalised values of ``keys``, concatenated along the last dimension."""
        return torch.cat([self(key, obs[key]) for key in keys], -1)
