"""Building blocks several methods share: the behaviour-cloning action error and a small RGB-D encoder."""

from __future__ import annotations

import torch
from torch import nn


def weighted_action_error(action: torch.Tensor, target: torch.Tensor, translation_weight: float) -> torch.Tensor:
    """Mean squared error of normalised actions, the three translation dimensions weighted (see
    ``BVCFConfig.translation_weight``): the behaviour-cloning term every method trained on demonstrations uses."""
    weight = torch.ones(action.shape[-1], device=action.device)
    weight[:3] = translation_weight
    return (weight * (action - target) ** 2).mean()


def conv_encoder(channels: int) -> nn.Sequential:
    """RGB-D (B, 4, H, W) -> (B, 2 * channels) features: four strided convolutions, then global average pooling."""
    c = channels
    return nn.Sequential(
        nn.Conv2d(4, c, 5, stride=2, padding=2), nn.GroupNorm(4, c), nn.ReLU(),
        nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.Conv2d(2 * c, 2 * c, 3, stride=2, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.Conv2d(2 * c, 2 * c, 3, stride=1, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.AdaptiveAvgPool2d(1), nn.Flatten())
