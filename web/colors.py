"""Colour maps of the web app: fusion weight -> colour, depth -> images."""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps

CONTROL_COLOR = np.array([0.16, 0.38, 0.92])  # w_v = 0: the control branch carries the fusion
VISION_COLOR = np.array([1.00, 0.50, 0.05])  # w_v = 1: vision carries it
MISSING_COLOR = np.array([0.55, 0.55, 0.55])  # a method without fusion weights


def weight_colors(w_v: np.ndarray) -> np.ndarray:
    """(N,) vision weights in [0, 1] -> (N, 3) uint8, blue (control) to orange (vision); NaN -> grey."""
    w = np.asarray(w_v, dtype=np.float64).reshape(-1)
    t = np.clip(np.nan_to_num(w, nan=0.0), 0.0, 1.0)[:, None]
    rgb = (1 - t) * CONTROL_COLOR + t * VISION_COLOR
    rgb[np.isnan(w)] = MISSING_COLOR
    return np.round(rgb * 255).astype(np.uint8)


def depth_image(depth_mm: np.ndarray, far_mm: float | None = None) -> np.ndarray:
    """(H, W) depth in mm -> (H, W, 3) uint8 (viridis, near = dark); no return (0) -> black."""
    depth = np.asarray(depth_mm, dtype=np.float64)
    valid = depth > 0
    if far_mm is None:
        far_mm = float(depth[valid].max()) if valid.any() else 1.0
    near = float(depth[valid].min()) if valid.any() else 0.0
    t = np.clip((depth - near) / max(far_mm - near, 1e-6), 0, 1)
    rgb = colormaps["viridis"](t)[..., :3]
    rgb[~valid] = 0
    return np.round(rgb * 255).astype(np.uint8)


def upscale(image: np.ndarray, min_width: int) -> np.ndarray:
    """Repeat pixels by the smallest whole factor that makes ``image`` at least ``min_width`` wide."""
    factor = max(1, -(-min_width // image.shape[1]))
    return np.repeat(np.repeat(image, factor, 0), factor, 1) if factor > 1 else image
