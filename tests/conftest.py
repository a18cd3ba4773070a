import os

os.environ.setdefault("MPLBACKEND", "Agg")

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch

import bvcf  # noqa: F401
from bvcf.agents.ur5e import constants as C
from bvcf.tasks.base import UR5eTableSandboxEnv
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

HELD_CUBE_MASS = 0.5  # kg
HELD_CUBE_HALF = 0.02  # m


@register_env("UR5eHeldCubeProbe-v0", max_episode_steps=500)
class HeldCubeProbe(UR5eTableSandboxEnv):
    """Test scene: a cube of known mass placed between the open jaws at reset."""

    def _load_scene(self, options):
        super()._load_scene(options)
        builder = self.scene.create_actor_builder()
        half = [HELD_CUBE_HALF] * 3
        builder.add_box_collision(half_size=half, density=HELD_CUBE_MASS / (2 * HELD_CUBE_HALF) ** 3)
        builder.add_box_visual(half_size=half)
        builder.initial_pose = sapien.Pose(p=[0, 0, HELD_CUBE_HALF])
        self.cube = builder.build(name="cube")

    def _initialize_episode(self, env_idx, options):
        super()._initialize_episode(env_idx, options)
        tcp = self.agent.tcp_pose.p
        self.cube.set_pose(Pose.create_from_pq(tcp))


@pytest.fixture(scope="session")
def sandbox_env():
    env = gym.make("UR5eTable-v1", obs_mode="rgb+depth+segmentation", control_mode="pd_ee_delta_pose")
    yield env
    env.close()


@pytest.fixture(scope="session")
def probe_env():
    env = gym.make("UR5eHeldCubeProbe-v0", obs_mode="state_dict", control_mode="pd_ee_target_delta_pose")
    yield env
    env.close()


def gripper_action(env, arm=None, gripper=1.0):
    action = torch.zeros(1, env.action_space.shape[-1])
    if arm is not None:
        action[0, : len(arm)] = torch.as_tensor(arm, dtype=torch.float32)
    action[0, -1] = gripper
    return action
