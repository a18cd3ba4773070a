"""The disturbance config: presets, overrides, validation, and the knobs applied so far."""

import gymnasium as gym
import pytest
import torch

import bvcf  # noqa: F401
from bvcf.tasks.disturbances import PRESETS, DisturbanceConfig, perturb_depth, resolve_disturbance


def test_presets_grow_in_strength():
    none, moderate, strong = (PRESETS[k] for k in ("none", "moderate", "strong"))
    assert none == DisturbanceConfig()
    for field in ("rgb_noise_std", "depth_dropout_prob", "push_force_n", "action_delay_steps"):
        assert getattr(none, field) <= getattr(moderate, field) < getattr(strong, field)


def test_overrides_and_bad_values():
    config = resolve_disturbance("strong", rgb_noise_std=1.5)
    assert config.rgb_noise_std == 1.5 and config.push_force_n == PRESETS["strong"].push_force_n
    with pytest.raises(ValueError, match=r"rgb_noise_std.*\[0.0, inf\]"):
        DisturbanceConfig(rgb_noise_std=-1)
    with pytest.raises(ValueError, match=r"depth_dropout_prob.*\[0.0, 1.0\]"):
        DisturbanceConfig(depth_dropout_prob=1.5)
    with pytest.raises(ValueError, match="valid: none, moderate, strong"):
        resolve_disturbance("hurricane")
    with pytest.raises(ValueError, match="unknown disturbance fields"):
        resolve_disturbance("none", wind=3)


def test_depth_noise_grows_with_distance_squared():
    gen = torch.Generator().manual_seed(0)
    near = torch.full((20000,), 500, dtype=torch.int16)
    far = torch.full((20000,), 1500, dtype=torch.int16)
    std_near = (perturb_depth(near, 0.0042, 0.0, gen).float() - 500).std()
    std_far = (perturb_depth(far, 0.0042, 0.0, gen).float() - 1500).std()
    assert float(std_far / std_near) == pytest.approx(9.0, rel=0.15)
    dropped = perturb_depth(near, 0.0, 0.1, gen)
    assert float((dropped == 0).float().mean()) == pytest.approx(0.1, abs=0.01)


def test_rgb_noise_is_reproducible_from_the_seed():
    env = gym.make("UR5eTable-v1", obs_mode="rgbd", camera_width=32, camera_height=32, rgb_noise_std=10.0)
    clean = gym.make("UR5eTable-v1", obs_mode="rgbd", camera_width=32, camera_height=32)
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    c, _ = clean.reset(seed=5)
    rgb = lambda o: o["sensor_data"]["scene_camera"]["rgb"].float()
    torch.testing.assert_close(rgb(a), rgb(b))
    assert float((rgb(a) - rgb(c)).std()) == pytest.approx(10.0, rel=0.2)
    env.close(), clean.close()


def test_action_delay_shifts_the_executed_action():
    delayed = gym.make("UR5eTable-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", action_delay_steps=2)
    prompt = gym.make("UR5eTable-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    heights = {}
    for name, env in (("delayed", delayed), ("prompt", prompt)):
        env.reset(seed=0)
        start = float(env.unwrapped.agent.tcp_pose.p[0, 2])
        lift = torch.tensor([[0, 0, 0.2, 0, 0, 0, 1.0]])
        heights[name] = []
        for _ in range(3):
            env.step(lift)
            heights[name].append(float(env.unwrapped.agent.tcp_pose.p[0, 2]) - start)
        env.close()
    assert heights["prompt"][0] > 0.015
    assert abs(heights["delayed"][0]) < 1e-3 and abs(heights["delayed"][1]) < 1e-3
    assert heights["delayed"][2] == pytest.approx(heights["prompt"][0], abs=2e-3)
