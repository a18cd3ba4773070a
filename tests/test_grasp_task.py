"""UR5eGrasp-v1: it makes, resets and steps in each obs mode; seeding; success for the expert only."""

import gymnasium as gym
import pytest
import torch

import bvcf  # noqa: F401
from bvcf.tasks.experts import GraspExpert
from bvcf.tasks.grasp import OBJECTS


@pytest.mark.parametrize("obs_mode", ["state", "state_dict", "rgbd"])
def test_grasp_steps_with_random_actions_without_nan(obs_mode):
    env = gym.make("UR5eGrasp-v1", obs_mode=obs_mode, camera_width=64, camera_height=64)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert torch.isfinite(reward).all()
    leaves = [obs] if isinstance(obs, torch.Tensor) else []
    stack = [obs] if isinstance(obs, dict) else []
    while stack:
        for value in stack.pop().values():
            (stack if isinstance(value, dict) else leaves).append(value)
    for leaf in leaves:
        assert torch.isfinite(leaf.float()).all()
    env.close()


def test_same_seed_same_start_different_seed_differs():
    env = gym.make("UR5eGrasp-v1", obs_mode="state")
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    torch.testing.assert_close(first, again)
    assert not torch.allclose(first, other)
    env.close()


def test_seeds_cover_several_shapes():
    env = gym.make("UR5eGrasp-v1", obs_mode="state")
    names = set()
    for seed in range(12):
        env.reset(seed=seed)
        names.add(env.unwrapped.object_specs[0].name)
    assert len(names) >= 4 and names <= {o.name for o in OBJECTS}
    env.close()


@pytest.fixture(scope="module")
def grasp_env():
    env = gym.make("UR5eGrasp-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    yield env
    env.close()


@pytest.mark.parametrize("seed", [0, 1])
def test_expert_succeeds(grasp_env, seed):
    grasp_env.reset(seed=seed)
    expert = GraspExpert(grasp_env)
    for _ in range(120):
        _, reward, _, _, info = grasp_env.step(expert.act())
        if info["success"][0]:
            break
    assert bool(info["success"][0])
    assert float(info["completion_time"][0]) > 0
    assert float(info["peak_contact_force"][0]) > 0.5


def test_zero_action_never_succeeds(grasp_env):
    grasp_env.reset(seed=0)
    zero = torch.zeros(1, grasp_env.action_space.shape[-1])
    for _ in range(30):
        _, _, _, _, info = grasp_env.step(zero)
        assert not bool(info["success"][0])


def test_dense_reward_rises_as_the_expert_works(grasp_env):
    grasp_env.reset(seed=1)
    expert = GraspExpert(grasp_env)
    rewards = []
    for _ in range(60):
        _, reward, _, _, _ = grasp_env.step(expert.act())
        rewards.append(float(reward[0]))
    assert max(rewards[-10:]) > rewards[0] + 0.5  # normalized dense reward: 1 at success
