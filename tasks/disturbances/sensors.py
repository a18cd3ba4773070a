"""Sensor noise: RGB noise, D435-like depth noise and dropouts, each frame, from the env's own generator (one per
camera and image)."""

from __future__ import annotations

import torch


def perturb_rgb(rgb: torch.Tensor, std: float, generator: torch.Generator) -> torch.Tensor:
    """uint8 (..., 3) image with additive Gaussian noise, clipped to [0, 255]."""
    if std <= 0:
        return rgb
    noise = torch.randn(rgb.shape, generator=generator) * std
    return (rgb.float() + noise.to(rgb.device)).round().clamp(0, 255).to(torch.uint8)


def perturb_depth(depth_mm: torch.Tensor, coeff: float, dropout: float, generator: torch.Generator) -> torch.Tensor:
    """int16 depth in mm with D435-like noise (std = coeff z^2) and dropouts to 0."""
    if coeff <= 0 and dropout <= 0:
        return depth_mm
    z = depth_mm.float() / 1000.0
    noisy = z + torch.randn(z.shape, generator=generator).to(z.device) * coeff * z**2
    out = torch.where(depth_mm > 0, (noisy * 1000.0).round().clamp(0, 32767), torch.zeros_like(noisy))
    if dropout > 0:
        drop = torch.rand(z.shape, generator=generator).to(z.device) < dropout
        out = torch.where(drop, torch.zeros_like(out), out)
    return out.to(torch.int16)
