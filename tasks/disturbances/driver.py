"""The driver a task calls: owns each env's generators (seeded by its episode seed, one per kind of draw) and
runs the sensor noise, scene effects and pushes at the right points of loading, reset, stepping and observing."""

from __future__ import annotations

import zlib

import numpy as np
import torch

from .config import DisturbanceConfig
from .pushes import Pushes
from .scene import SceneEffects
from .sensors import perturb_depth, perturb_rgb

EVENTS = ("object_push", "arm_push", "occluded")
"""Disturbance events reported per control step: an object velocity kick began, a wrist force is
acting, the occluder is within half its sweep of the scene camera's line of sight."""


def stream_seed(episode_seed: int, *names: str) -> int:
    """The seed of the draws called ``names`` (a kind of effect, and the camera where it is one camera's) in the
    episode of ``episode_seed``: a hash of both, the same in every process."""
    key = [int(episode_seed) % 2**64, *(zlib.crc32(name.encode()) for name in names)]
    return int(np.random.SeedSequence(key).generate_state(1, np.uint64)[0])


class EpisodeStreams:
    """Per env, one ``torch.Generator`` for each kind of draw, seeded by :func:`stream_seed` from the env's
    episode seed: ``streams("pushes")`` is the list of the envs' push generators, ``streams("rgb_noise", uid)``
    that of one camera's RGB noise."""

    # Each kind its own stream, rather than one generator per env for all: how many draws a kind makes depends
    # on what the env renders (which cameras exist, which textures they give) and on which knobs are on, and
    # with one shared generator an extra camera (the scene camera a recording turns on) shifted the pushes and
    # so changed the episode.

    def __init__(self, num_envs: int):
        self.episode_seeds = [0] * num_envs
        self.generators: dict[tuple[str, ...], list[torch.Generator]] = {}

    def reset(self, i: int, episode_seed: int) -> None:
        """Start env ``i``'s streams of the episode of ``episode_seed``."""
        self.episode_seeds[i] = int(episode_seed)
        for names, generators in self.generators.items():
            generators[i].manual_seed(stream_seed(episode_seed, *names))

    def __call__(self, *names: str) -> list[torch.Generator]:
        # a stream first asked for mid-episode starts where it would have at the reset: nothing drew from it
        if names not in self.generators:
            self.generators[names] = [torch.Generator().manual_seed(stream_seed(seed, *names))
                                      for seed in self.episode_seeds]
        return self.generators[names]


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
        self.streams = EpisodeStreams(num_envs)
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
            self.streams.reset(i, int(seeds[i]))
            self.scene.reset(env, i, self.streams)
        self.pushes.reset(env_idx)
        self.scene.update(env, env_idx)

    def before_control_step(self, env) -> None:
        self.scene.update(env)
        self.pushes.before_control_step(env, self.streams("pushes"))

    def before_simulation_step(self, env) -> None:
        self.pushes.before_simulation_step(env)

    # observations ---------------------------------------------------------------
    def perturb_images(self, data: dict) -> dict:
        c = self.config
        for uid, camera in data.items():
            for key, perturb, args in (("rgb", perturb_rgb, (c.rgb_noise_std,)),
                                       ("depth", perturb_depth, (c.depth_noise_coeff, c.depth_dropout_prob))):
                if key in camera and any(a > 0 for a in args):
                    generators = self.streams(f"{key}_noise", uid)
                    camera[key] = torch.cat([perturb(camera[key][i:i + 1], *args, generators[i])
                                             for i in range(camera[key].shape[0])])
        return data

    def nominal_sensor_params(self, params: dict) -> dict:
        """Camera parameters as calibrated, i.e. without the extrinsic jitter."""
        return self.scene.nominal_sensor_params(params)
