"""The UR5e in simulation: gripper, end-effector control, wrist F/T sensor, cameras, bad input."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from bvcf.agents.ur5e import WRIST_CAMERA_UID, FTSensorConfig
from bvcf.agents.ur5e import constants as C
from bvcf.tasks.base import SCENE_CAMERA_UID

from conftest import HELD_CUBE_MASS, gripper_action


def test_gripper_opens_to_stroke_and_closes(sandbox_env):
    sandbox_env.reset(seed=0)
    agent = sandbox_env.unwrapped.agent
    for _ in range(15):
        sandbox_env.step(gripper_action(sandbox_env, gripper=-1.0))
    assert float(agent.gripper_opening()[0]) < 1e-3
    for _ in range(15):
        sandbox_env.step(gripper_action(sandbox_env, gripper=1.0))
    assert float(agent.gripper_opening()[0]) == pytest.approx(C.GRIPPER_STROKE, abs=1e-3)


def test_ee_delta_pose_moves_tcp_by_commanded_delta(sandbox_env):
    sandbox_env.reset(seed=0)
    agent = sandbox_env.unwrapped.agent
    start = agent.tcp_pose.p.clone()
    delta = torch.tensor([0.03, -0.02, 0.025])
    scale = agent.controller.controllers["arm"].config.pos_upper
    sandbox_env.step(gripper_action(sandbox_env, arm=delta / scale))
    error = float((agent.tcp_pose.p - start - delta).norm())
    assert error <= 2e-3, f"TCP {error * 1e3:.2f} mm off the commanded delta"


def test_ft_sensor_reads_held_object_weight(probe_env):
    probe_env.reset(seed=0)
    env = probe_env.unwrapped
    for _ in range(20):
        obs, *_ = probe_env.step(gripper_action(probe_env, gripper=-1.0))
    assert bool(env.agent.is_grasping(env.cube)[0])
    lift = torch.tensor([0.0, 0.0, 0.01]) / env.agent.controller.controllers["arm"].config.pos_upper
    for _ in range(10):
        probe_env.step(gripper_action(probe_env, arm=lift, gripper=-1.0))
    for _ in range(10):
        obs, *_ = probe_env.step(gripper_action(probe_env, gripper=-1.0))
    wrench = obs["extra"]["ft_wrench"][0]
    weight = HELD_CUBE_MASS * 9.81
    assert float(env.cube.pose.p[0, 2]) > 0.3, "the cube should be lifted"
    # the gripper points down, so the flange z axis is the direction of gravity
    assert float(wrench[2]) == pytest.approx(weight, rel=0.05)
    assert float(wrench[:3].norm()) == pytest.approx(weight, rel=0.05)


def test_ft_sensor_reads_about_zero_in_free_motion(sandbox_env):
    sandbox_env.reset(seed=1)
    agent = sandbox_env.unwrapped.agent
    scale = agent.controller.controllers["arm"].config.pos_upper
    readings = []
    for step in range(12):
        direction = torch.tensor([0.005, 0.003, -0.002]) * (1 if step < 6 else -1)
        obs, *_ = sandbox_env.step(gripper_action(sandbox_env, arm=direction / scale))
        readings.append(obs["extra"]["ft_wrench"][0])
    cruise = torch.stack(readings[1:6] + readings[7:])  # away from the two velocity jumps
    assert float(cruise[:, :3].norm(dim=1).max()) < 0.5
    assert float(cruise[:, 3:].norm(dim=1).max()) < 0.1
    assert agent.ft_sensor.tool_mass > 0.9  # there is a real tool load being compensated


def test_ft_sensor_noise_bias_and_filter(probe_env):
    agent = probe_env.unwrapped.agent
    bias = (1.0, -2.0, 0.5, 0.0, 0.1, 0.0)
    agent.configure_ft_sensor(FTSensorConfig(bias=bias))
    probe_env.reset(seed=0)
    sensor = agent.ft_sensor

    def sample(generator=None):
        """one new reading: a sub-step's wrench sampled, then read, minus the ideal wrench"""
        sensor.accumulate()
        return (sensor.read(None if generator is None else [generator]) - sensor.ideal_wrench())[0]

    np.testing.assert_allclose(sample().numpy(), bias, atol=1e-5)
    agent.configure_ft_sensor(FTSensorConfig(force_noise_std=0.5))
    sensor, gen = agent.ft_sensor, torch.Generator().manual_seed(0)
    samples = torch.stack([sample(gen) for _ in range(400)])
    assert float(samples[:, :3].std()) == pytest.approx(0.5, rel=0.15)
    assert float(samples[:, 3:].abs().max()) == 0.0
    agent.configure_ft_sensor(FTSensorConfig(force_noise_std=0.5, lowpass_cutoff_hz=1.0))
    sensor, gen = agent.ft_sensor, torch.Generator().manual_seed(0)
    filtered = torch.stack([sample(gen) for _ in range(400)])
    assert float(filtered[50:, :3].std(dim=0).max()) < 0.5 * float(samples[:, :3].std())
    agent.configure_ft_sensor(FTSensorConfig())
    with pytest.raises(ValueError, match="force_noise_std"):
        FTSensorConfig(force_noise_std=-1.0)


def test_cameras_render_rgbd_and_show_the_robot(sandbox_env):
    obs, _ = sandbox_env.reset(seed=0)
    wrist = obs["sensor_data"][WRIST_CAMERA_UID]
    assert wrist["rgb"].dtype == torch.uint8 and wrist["depth"].dtype == torch.int16
    assert float((wrist["depth"] > 0).float().mean()) > 0.5
    seg = obs["sensor_data"][SCENE_CAMERA_UID]["segmentation"][0, ..., 0]
    robot_ids = {int(link._objs[0].entity.per_scene_id) for link in sandbox_env.unwrapped.agent.robot.get_links()}
    visible = torch.isin(seg, torch.tensor(sorted(robot_ids), dtype=seg.dtype))
    assert float(visible.float().mean()) > 0.01, "the robot should fill part of the scene camera's view"


def test_unknown_control_mode_lists_valid_ones():
    with pytest.raises(ValueError, match="pd_ee_delta_pose"):
        gym.make("UR5eTable-v1", control_mode="pd_fly")


def test_unknown_robot_uid_lists_valid_ones():
    with pytest.raises(ValueError, match="valid: ur5e"):
        gym.make("UR5eTable-v1", robot_uids="panda_typo")
