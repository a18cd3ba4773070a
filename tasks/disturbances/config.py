"""The disturbance knobs, their valid ranges and the presets: the one home of every knob (see the package
docstring for how each acts)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Optional, Union

# D435 depth RMS error grows with distance squared:
# sigma_z = z^2 * subpixel / (focal_px * baseline); with a 0.08 px subpixel,
# 50 mm baseline and about 380 px focal length at 640 x 480 this is 0.0042 z^2.
D435_DEPTH_NOISE_COEFF = 0.0042  # 1/m


@dataclass(frozen=True)
class DisturbanceConfig:
    rgb_noise_std: float = 0.0
    """std of additive Gaussian noise on RGB, in 0-255 intensity units"""
    depth_noise_coeff: float = 0.0
    """depth noise std = coeff * z^2 (m, z in m); ``D435_DEPTH_NOISE_COEFF`` is a D435"""
    depth_dropout_prob: float = 0.0
    """probability that a depth pixel reads 0 (no return)"""
    light_intensity_range: float = 0.0
    """relative range of the key light's intensity, drawn per episode and drifting within it"""
    light_color_jitter: float = 0.0
    """per-channel relative jitter of the key light's colour"""
    light_direction_jitter_deg: float = 0.0
    light_change_period_s: float = 0.0
    """period of the within-episode light drift; 0 for none"""
    occlusion_prob: float = 0.0
    """probability per episode that a moving occluder crosses the cameras' view"""
    occluder_size: float = 0.0
    """edge of the occluder, m"""
    camera_position_jitter_mm: float = 0.0
    """calibration error of the camera extrinsics, per episode"""
    camera_rotation_jitter_deg: float = 0.0
    push_force_n: float = 0.0
    """N, horizontal force of a push on the arm's wrist"""
    push_object_speed: float = 0.0
    """m/s, horizontal velocity change of a push on the object"""
    push_rate_hz: float = 0.0
    """mean number of pushes per second (Poisson)"""
    action_delay_steps: int = 0
    """control steps between a policy's action and its execution"""
    ft_force_noise_std: float = 0.0
    """N, white noise on each force axis of the wrist sensor"""
    ft_torque_noise_std: float = 0.0
    """N m"""

    def __post_init__(self):
        for f in fields(self):
            low, high = FIELD_RANGES.get(f.name, (0.0, math.inf))
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) \
                    or not low <= value <= high:
                upper = f"{high}]" if math.isfinite(high) else "inf), finite"
                raise ValueError(f"DisturbanceConfig.{f.name} = {value!r} is out of range; valid: [{low}, {upper}")
        if not float(self.action_delay_steps).is_integer():
            raise ValueError(f"DisturbanceConfig.action_delay_steps must be an integer, got {self.action_delay_steps!r}")


FIELD_RANGES: dict[str, tuple[float, float]] = {
    "depth_dropout_prob": (0.0, 1.0),
    "occlusion_prob": (0.0, 1.0),
    "light_intensity_range": (0.0, 1.0),
    "light_color_jitter": (0.0, 1.0),
    "light_direction_jitter_deg": (0.0, 90.0),
    "camera_rotation_jitter_deg": (0.0, 45.0),
    "action_delay_steps": (0, 50),
}
FIELD_NAMES = frozenset(f.name for f in fields(DisturbanceConfig))

PRESETS: dict[str, DisturbanceConfig] = {
    "none": DisturbanceConfig(),
    "moderate": DisturbanceConfig(
        rgb_noise_std=3.0, depth_noise_coeff=D435_DEPTH_NOISE_COEFF, depth_dropout_prob=0.01,
        light_intensity_range=0.3, light_color_jitter=0.1, light_direction_jitter_deg=15.0, light_change_period_s=4.0,
        occlusion_prob=0.3, occluder_size=0.06, camera_position_jitter_mm=3.0, camera_rotation_jitter_deg=1.0,
        push_force_n=20.0, push_object_speed=0.05, push_rate_hz=0.3, action_delay_steps=1, ft_force_noise_std=0.2, ft_torque_noise_std=0.01),
    "strong": DisturbanceConfig(
        rgb_noise_std=8.0, depth_noise_coeff=2 * D435_DEPTH_NOISE_COEFF, depth_dropout_prob=0.05,
        light_intensity_range=0.6, light_color_jitter=0.25, light_direction_jitter_deg=35.0, light_change_period_s=2.0,
        occlusion_prob=0.7, occluder_size=0.1, camera_position_jitter_mm=8.0, camera_rotation_jitter_deg=3.0,
        push_force_n=50.0, push_object_speed=0.15, push_rate_hz=0.6, action_delay_steps=2, ft_force_noise_std=0.6, ft_torque_noise_std=0.03),
}


DEFAULT_LEVEL = "default"
"""the evaluation level that means each task's own preset (``default_disturbance``: none for grasp and peg
insertion, moderate for dynamic operations)"""


def level_disturbance(level: str) -> Optional[str]:
    """The ``disturbance`` kwarg of an evaluation level: None (the task's own) for :data:`DEFAULT_LEVEL`."""
    return None if level == DEFAULT_LEVEL else level


def resolve_disturbance(disturbance: Union[str, DisturbanceConfig, None] = "none", **overrides) -> DisturbanceConfig:
    """A preset name or a config, with any fields overridden."""
    if disturbance is None:
        disturbance = "none"
    if isinstance(disturbance, str):
        if disturbance not in PRESETS:
            raise ValueError(f"unknown disturbance level {disturbance!r}; valid: {', '.join(PRESETS)}")
        disturbance = PRESETS[disturbance]
    unknown = set(overrides) - FIELD_NAMES
    if unknown:
        raise ValueError(f"unknown disturbance fields {sorted(unknown)}; valid: {', '.join(sorted(FIELD_NAMES))}")
    return dataclasses.replace(disturbance, **overrides)
