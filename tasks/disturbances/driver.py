"""The driver a task calls: owns each env's generator (seeded by its episode seed) and runs the sensor noise,
scene effects and pushes at the right points of loading, reset, stepping and observing."""

from __future__ import annotations


import numpy as np
import torch

from .config import DisturbanceConfig
from .pushes import Pushes
from .scene import SceneEffects
from .sensors import perturb_depth, perturb_rgb

EVENTS = ("object_push", "arm_push", "occluded")
"""Disturbance events reported per control step: an object velocity kick began, a wrist force is
acting, the occluder is within half its sweep of the scene camera's line of sight."""


class DisturbanceDriver:
    """Applies a :class:`DisturbanceConfig` to a running ManiSkill scene.

    The env calls ``build_occluder`` and ``attach_lights`` while loading,
    ``capture_cameras`` after each reconfiguration, ``reset`` for the
    environments being reset, ``before_control_step`` and
    ``before_simulation_step`` while stepping, and passes observations through
    ``perturb_images`` and ``nominal_sensor_params``.
    """

    def __init__(self, config: DisturbanceConfig, num_envs: int):
        self.config = config
        self.num_envs = num_envs
        self.generators = [torch.Generator() for _ in range(num_envs)]
        self.scene = SceneEffects(config, num_envs)
        self.pushes = Pushes(config, num_envs)

    @property
    def events(self) -> dict[str, torch.Tensor]:
        """what happened in each env during the last control step (see :data:`EVENTS`)"""
        return dict(object_push=self.pushes.object_kicked, arm_push=self.pushes.arm_pushed,
                    occluded=self.scene.occluded)

    # loading -------------------------------------------------------------------
    def build_occluder(self, scene) -> None:
        self.scene.build_occluder(scene)

    def attach_lights(self, scene) -> None:
        self.scene.attach_lights(scene)

    def capture_cameras(self, sensors: dict) -> None:
        self.scene.capture_cameras(sensors)

    # episodes -------------------------------------------------------------------
    def reset(self, env, env_idx: torch.Tensor) -> None:
        # ManiSkill keeps the episode seeds only privately; None before the first seeded reset
        seeds = env._episode_seed if env._episode_seed is not None else np.zeros(self.num_envs, dtype=np.int64)
        for i in env_idx.tolist():
            generator = self.generators[i]
            generator.manual_seed(int(seeds[i]) * 2 + 1)  # a stream of its own, apart from the task's numpy draws
            self.scene.reset(env, i, generator)
        self.pushes.reset(env_idx)
        self.scene.update(env, env_idx)

    def before_control_step(self, env) -> None:
        self.scene.update(env)
        self.pushes.before_control_step(env, self.generators)

    def before_simulation_step(self, env) -> None:
        self.pushes.before_simulation_step(env)

    # observations ---------------------------------------------------------------
    def perturb_images(self, data: dict) -> dict:
        c = self.config
        for camera in data.values():
            for key, perturb, args in (("rgb", perturb_rgb, (c.rgb_noise_std,)),
                                       ("depth", perturb_depth, (c.depth_noise_coeff, c.depth_dropout_prob))):
                if key in camera and any(a > 0 for a in args):
                    camera[key] = torch.cat([perturb(camera[key][i:i + 1], *args, self.generators[i])
                                             for i in range(camera[key].shape[0])])
        return data

    def nominal_sensor_params(self, params: dict) -> dict:
        """Camera parameters as calibrated, i.e. without the extrinsic jitter."""
        return self.scene.nominal_sensor_params(params)
