"""One config object for every perturbation of our tasks, with presets, and the driver that applies it.

    gym.make("UR5eGrasp-v1", disturbance="moderate")                # a preset
    gym.make("UR5eGrasp-v1", disturbance="strong", rgb_noise_std=4)  # a preset, one knob changed

Every knob is a field of :class:`DisturbanceConfig`; any field can be passed
to ``gym.make`` as a keyword and overrides the preset. Random draws come from
generators seeded with the episode seed, one for each kind of effect (and each
camera's own), so every method evaluated on the same seeds sees the same
disturbances, and a seed fixes the episode whatever is rendered or recorded:
a camera turned on or off draws noise only from its own generators.

How each knob acts (all per environment, all drawn from generators seeded
with that environment's episode seed):

- ``rgb_noise_std``: additive Gaussian noise on every RGB pixel, each frame.
- ``depth_noise_coeff``, ``depth_dropout_prob``: RealSense-D435-like depth
  error with std ``coeff * z^2`` and pixels that read 0 (no return), each frame.
- ``light_*``: the illumination (key directional light and ambient) is scaled per episode
  by ``u0 ~ U[1 - r, 1 + r]`` and within the episode by
  ``1 + r sin(2 pi t / period + phase)``, clipped at 5%; its colour per channel by
  ``1 + U[-c, c]``; the key light's direction is tilted by up to ``light_direction_jitter_deg``
  per episode and swings about the vertical by that angle with the same period.
- ``occlusion_prob``, ``occluder_size``: with this probability per episode a
  dark box of that edge sweeps back and forth (period ``OCCLUDER_PERIOD_S``)
  across the scene camera's line of sight to the workspace centre, hiding
  the workspace part of the time. It has no collision shape.
- ``camera_*_jitter``: calibration error. Each camera's true pose is its
  nominal pose moved by exactly ``camera_position_jitter_mm`` in a random
  direction and turned by exactly ``camera_rotation_jitter_deg`` about a random
  axis, per episode, while the reported ``sensor_param`` extrinsics stay nominal.
- ``push_*``: pushes start as a Poisson process of rate ``push_rate_hz``; each
  picks the object (when the task has one) or the arm with equal odds (only
  one of them when the other's magnitude is 0). An
  arm push is a horizontal force of ``push_force_n`` on the wrist for
  ``PUSH_DURATION_S``, applied as joint torques ``J^T F``; an object push is a
  horizontal velocity change of ``push_object_speed``.
- ``action_delay_steps``: a FIFO between the policy and the controller.
- ``ft_*_noise_std``: white noise on the wrist force/torque reading.

Modules: :mod:`.config` (the knobs, ranges and presets), :mod:`.sensors`
(image noise), :mod:`.scene` (lights, occluder, camera jitter),
:mod:`.pushes` (external forces), :mod:`.delay` (control delay) and
:mod:`.driver`, which the task calls and which owns the per-env generators
(:class:`.driver.EpisodeStreams`).
"""

from .config import (D435_DEPTH_NOISE_COEFF, DEFAULT_LEVEL, FIELD_NAMES, FIELD_RANGES, PRESETS, DisturbanceConfig,
                     level_disturbance, resolve_disturbance)
from .delay import ActionDelay
from .driver import EVENTS, DisturbanceDriver
from .pushes import PUSH_DURATION_S
from .scene import OCCLUDER_PARK, OCCLUDER_PERIOD_S
from .sensors import perturb_depth, perturb_rgb

__all__ = ["ActionDelay", "D435_DEPTH_NOISE_COEFF", "DEFAULT_LEVEL", "DisturbanceConfig", "DisturbanceDriver", "EVENTS",
           "FIELD_NAMES", "FIELD_RANGES", "OCCLUDER_PARK", "OCCLUDER_PERIOD_S", "PRESETS", "PUSH_DURATION_S",
           "level_disturbance", "perturb_depth", "perturb_rgb", "resolve_disturbance"]
