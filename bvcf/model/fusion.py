"""Uncertainty-aware adaptive fusion (UAAF), eq. 2, 13-14."""

from __future__ import annotations

import torch
from torch import nn


def uaaf_weights(sigma_v: torch.Tensor, sigma_c: torch.Tensor, beta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 13: w_v = exp(-beta sigma_v) / (exp(-beta sigma_v) + exp(-beta sigma_c)), w_c = 1 - w_v."""
    w_v = torch.sigmoid(-beta * (sigma_v - sigma_c))  # the same softmax over two, written stably
    return w_v, 1.0 - w_v


FUSION_MODES = ("uncertainty", "equal", "learned")


class UAAF(nn.Module):
    """Fuses the visual state x_v and the control state x_c, both projected to ``dim``:
    x_f = w_v x_v + w_c x_c (eq. 2 / 14).

    ``mode``: ``uncertainty`` is UAAF (eq. 13); ``equal`` fixes w_v = w_c = 1/2 (the no-UAAF ablation);
    ``learned`` makes w_v = sigmoid(a) with one learned scalar a, the same for every input (the static
    attention fusion baseline)."""

    def __init__(self, visual_dim: int, control_dim: int, dim: int, beta: float = 1.0, mode: str = "uncertainty"):
        super().__init__()
        if mode not in FUSION_MODES:
            raise ValueError(f"unknown fusion mode {mode!r}; valid: {', '.join(FUSION_MODES)}")
        self.visual = nn.Linear(visual_dim, dim)
        self.control = nn.Linear(control_dim, dim)
        self.beta = beta
        self.mode = mode
        self.static_logit = nn.Parameter(torch.zeros(())) if mode == "learned" else None

    def weights(self, sigma_v: torch.Tensor, sigma_c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(w_v, w_c), each (B,): eq. 13 in ``uncertainty`` mode, the mode's fixed or learned weight otherwise."""
        if self.mode == "uncertainty":
            return uaaf_weights(sigma_v, sigma_c, self.beta)
        logit = self.static_logit if self.mode == "learned" else torch.zeros((), device=sigma_v.device)
        w_v = torch.sigmoid(logit).expand_as(sigma_v)
        return w_v, 1.0 - w_v

    def fuse(self, f_v: torch.Tensor, control_state: torch.Tensor, w_v: torch.Tensor):
        """Eq. 14 with given weights: (x_f, x_v, x_c)."""
        x_v, x_c = self.visual(f_v), self.control(control_state)
        return w_v[:, None] * x_v + (1.0 - w_v)[:, None] * x_c, x_v, x_c

    def forward(self, f_v: torch.Tensor, control_state: torch.Tensor, sigma_v: torch.Tensor, sigma_c: torch.Tensor):
        w_v, w_c = self.weights(sigma_v, sigma_c)
        x_f, x_v, x_c = self.fuse(f_v, control_state, w_v)
        return x_f, x_v, x_c, w_v, w_c
