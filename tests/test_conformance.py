"""The tasks as another ManiSkill project uses them: state round trips, reproducible resets, action checks,
the control modes ManiSkill's tools expect, and ManiSkill's own command-line tools on our ids."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import bvcf  # noqa: F401
from bvcf.agents.ur5e import FTSensorConfig
from bvcf.maniskill import resolve_module
from mani_skill.utils import common

TASKS = ("UR5eGrasp-v1", "UR5ePegInsertion-v1", "UR5eDynamicOps-v1")


def flat(obs) -> torch.Tensor:
    return common.flatten_state_dict(obs, use_torch=True)


def moving_action(task: str) -> torch.Tensor:
    """A command that moves the arm (and keeps the peg task's gripper closed on its peg)."""
    action = torch.tensor([[0.5, -0.3, -0.5, 0.0, 0.0, 0.2, 1.0]])
    if task == "UR5ePegInsertion-v1":
        action[0, -1] = -1.0
    return action


@pytest.mark.parametrize("task", TASKS)
def test_a_state_round_trip_restores_every_observation(task):
    env = gym.make(task, obs_mode="state_dict", control_mode="pd_ee_delta_pose",
                   ft_sensor=FTSensorConfig(lowpass_cutoff_hz=10.0))
    env.reset(seed=2)
    for _ in range(4):  # a non-zero wrench and filter memory to restore
        env.step(moving_action(task))
    state = env.unwrapped.get_state_dict()
    before = env.unwrapped.get_obs()
    assert float(before["extra"]["ft_wrench"].abs().max()) > 0, "the test needs a non-zero reading to restore"
    for _ in range(3):
        env.step(-moving_action(task))
    env.unwrapped.set_state_dict(state)
    after = env.unwrapped.get_obs()
    torch.testing.assert_close(flat(after), flat(before), rtol=0, atol=1e-6)
    env.close()


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("reconfiguration_freq", [0, 1])
def test_reset_after_steps_gives_a_fresh_envs_first_observation(task, reconfiguration_freq):
    kwargs = dict(obs_mode="state_dict", control_mode="pd_ee_delta_pose", reconfiguration_freq=reconfiguration_freq)
    used = gym.make(task, **kwargs)
    used.reset(seed=5)
    for _ in range(6):
        used.step(moving_action(task))
    again, _ = used.reset(seed=5)
    fresh = gym.make(task, **kwargs)
    first, _ = fresh.reset(seed=5)
    torch.testing.assert_close(flat(again), flat(first), rtol=0, atol=1e-6)
    # the sensor starts every episode tared, whatever ran before
    torch.testing.assert_close(again["extra"]["ft_wrench"], torch.zeros(1, 6))
    used.close()
    fresh.close()


@pytest.mark.parametrize("task", ["UR5eGrasp-v1", "UR5eDynamicOps-v1"])
def test_a_non_finite_action_is_refused_when_given(task):
    env = gym.make(task, obs_mode="state_dict", control_mode="pd_ee_delta_pose")  # dynamic ops delays actions
    env.reset(seed=0)
    bad = torch.zeros(1, 7)
    bad[0, 2] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        env.step(bad)
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.full((1, 7), np.inf, dtype=np.float32))
    env.close()


@pytest.mark.parametrize("mode", ["pd_ee_delta_pos", "pd_joint_target_delta_pos", "pd_ee_pose"])
def test_control_modes_of_maniskill_tools_move_the_tcp(mode):
    env = gym.make("UR5eTable-v1", obs_mode="state_dict", control_mode=mode)
    obs, _ = env.reset(seed=0)
    start = obs["extra"]["tcp_pose"][0, :3].clone()
    base = env.unwrapped
    hold = base.hold_action()
    if mode == "pd_ee_pose":  # the hold action of an absolute mode is the pose the TCP has
        for _ in range(5):
            obs, *_ = env.step(hold)
        torch.testing.assert_close(obs["extra"]["tcp_pose"][0, :3], start, rtol=0, atol=2e-3)
        target = hold.clone()
        target[0, 2] -= 0.05  # 5 cm down in the base frame
    else:
        target = torch.zeros_like(hold)
        target[0, -1] = 1.0
        if mode == "pd_ee_delta_pos":
            target[0, 2] = -0.5  # 5 cm down per step (0.1 m per unit)
        else:
            target[0, 1] = 0.3  # shoulder lift
    for _ in range(10):
        obs, *_ = env.step(target)
    moved = float(torch.linalg.norm(obs["extra"]["tcp_pose"][0, :3] - start))
    assert moved > 0.03, f"{mode}: the TCP moved {moved * 1000:.1f} mm"
    if mode in ("pd_ee_delta_pos", "pd_ee_pose"):
        assert float(obs["extra"]["tcp_pose"][0, 2]) < float(start[2]) - 0.03
    env.close()


def test_maniskill_own_demo_runs_on_our_ids():
    result = subprocess.run(
        [sys.executable, "-m", "bvcf.maniskill", "mani_skill.examples.demo_random_action", "-e", "UR5eGrasp-v1",
         "--render-mode", "none", "--quiet", "-s", "0", "-o", "state"],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "Traceback" not in result.stderr


def test_a_module_outside_mani_skill_is_refused():
    with pytest.raises(ValueError, match="not a ManiSkill module"):
        resolve_module("os")
    with pytest.raises(ValueError, match="no module named"):
        resolve_module("mani_skill.examples.no_such_demo")
    result = subprocess.run([sys.executable, "-m", "bvcf.maniskill", "shutil"], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 1 and result.stderr.startswith("error: ")
