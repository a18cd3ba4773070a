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


class SpatialSoftArgmax(nn.Module):
    """(B, K, h, w) feature maps -> (B, 2K): each map's expected (x, y) in [-1, 1] under its softmax over pixels
    (Levine et al. 2016's spatial softmax, which Diffusion Policy's reference encoder uses in place of global
    average pooling: averaging throws away where in the image a feature is, and with it where the object is)."""

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        b, k, h, w = maps.shape
        p = torch.softmax(maps.flatten(2), dim=-1).view(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        x = (p.sum(2) * xs).sum(-1)
        y = (p.sum(3) * ys).sum(-1)
        return torch.stack([x, y], -1).flatten(1)


def conv_encoder(channels: int) -> nn.Sequential:
    """RGB-D (B, 4, H, W) -> (B, 2 * channels) features: four convolutions (three strided), a 1x1 convolution to
    ``channels`` keypoint maps, and a spatial soft-argmax (each map's expected image position)."""
    c = channels
    return nn.Sequential(
        nn.Conv2d(4, c, 5, stride=2, padding=2), nn.GroupNorm(4, c), nn.ReLU(),
        nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.Conv2d(2 * c, 2 * c, 3, stride=2, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.Conv2d(2 * c, 2 * c, 3, stride=1, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.Conv2d(2 * c, c, 1), SpatialSoftArgmax())
