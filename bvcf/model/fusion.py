"""Uncertainty-aware adaptive fusion (UAAF), eq. 2, 13-14."""

from __future__ import annotations

import torch
from torch import nn


def uaaf_weights(sigma_v: torch.Tensor, sigma_c: torch.Tensor, beta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 13: w_v = exp(-beta sigma_v) / (exp(-beta sigma_v) + exp(-beta sigma_c)), w_c = 1 - w_v."""
    w_v = torch.sigmoid(-beta * (sigma_v - sigma_c))  # the same softmax over two, written stably
    return w_v, 1.0 - w_v


class UAAF(nn.Module):
    """Fuses the visual state x_v and the control state x_c, both projected to ``dim``:
    x_f = w_v x_v + w_c x_c (eq. 2 / 14). ``adaptive=False`` fixes w_v = w_c = 1/2 (the no-UAAF ablation)."""

    def __init__(self, visual_dim: int, control_dim: int, dim: int, beta: float = 1.0, adaptive: bool = True):
        super().__init__()
        self.visual = nn.Linear(visual_dim, dim)
        self.control = nn.Linear(control_dim, dim)
        self.beta = beta
        self.adaptive = adaptive

    def forward(self, f_v: torch.Tensor, control_state: torch.Tensor, sigma_v: torch.Tensor, sigma_c: torch.Tensor):
        x_v, x_c = self.visual(f_v), self.control(control_state)
        if self.adaptive:
            w_v, w_c = uaaf_weights(sigma_v, sigma_c, self.beta)
        else:
            w_v = torch.full_like(sigma_v, 0.5)
            w_c = 1.0 - w_v
        x_f = w_v[:, None] * x_v + w_c[:, None] * x_c
        return x_f, x_v, x_c, w_v, w_c
