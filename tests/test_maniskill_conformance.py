"""Our tasks under the checks of ManiSkill's own environment tests (``tests/test_envs.py`` of ManiSkill): a seed
fixes an episode whatever episodes ran before it in the same env, and the flat ``get_state`` / ``set_state``
round trip restores every observation, the wrist F/T reading included."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import bvcf  # noqa: F401
from bvcf.agents.ur5e import FTSensorConfig
from mani_skill.utils import common

TASKS = ("UR5eGrasp-v1", "UR5ePegInsertion-v1", "UR5eDynamicOps-v1")
SEQUENCE_STEPS = 17  # as ManiSkill's test: three episodes of five steps and two steps into the fourth


def flat(obs) -> torch.Tensor:
    return common.flatten_state_dict(obs, use_torch=True) if isinstance(obs, dict) else obs


def random_actions(env, count: int, seed: int = 0) -> list[np.ndarray]:
    """``count`` actions drawn uniformly from the env's action space, the same on every run."""
    space = env.action_space
    rng = np.random.RandomState(seed)
    return [rng.uniform(space.low, space.high).astype(np.float32) for _ in range(count)]


def moving_action(task: str) -> torch.Tensor:
    """A ``pd_ee_delta_pose`` command that moves the arm (and keeps the peg task's gripper closed on its peg)."""
    action = torch.tensor([[0.5, -0.3, -0.5, 0.0, 0.0, 0.2, 1.0]])
    if task == "UR5ePegInsertion-v1":
        action[0, -1] = -1.0
    return action


def run_sequence(env, actions) -> tuple[torch.Tensor, torch.Tensor]:
    """ManiSkill's seeded sequence: reset with seed 2000, then step through ``actions``, resetting without a seed
    at each truncation; the last observation and the flat state."""
    obs, _ = env.reset(seed=2000)
    for action in actions:
        obs, _, _, truncated, _ = env.step(action)
        if bool(truncated):
            obs, _ = env.reset()
    return flat(obs).clone(), env.unwrapped.get_state().clone()


@pytest.mark.parametrize("task", TASKS)
def test_a_seeded_sequence_of_episodes_repeats(task):
    # ManiSkill's test_env_seeded_sequence_reset: each unseeded reset draws its episode seed from the main RNG
    # the seeded reset set, so the second pass must replay the first exactly
    env = gym.make(task, obs_mode="state", max_episode_steps=5, enhanced_determinism=True)
    for draw in range(3):  # ManiSkill draws the actions afresh each run; a few draws stand for that
        actions = random_actions(env, SEQUENCE_STEPS, seed=draw)
        first_obs, first_state = run_sequence(env, actions)
        obs, state = run_sequence(env, actions)
        torch.testing.assert_close(obs, first_obs, rtol=0, atol=1e-6)
        torch.testing.assert_close(state, first_state, rtol=0, atol=1e-6, equal_nan=True)  # NaN: no filter memory
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_an_episode_after_others_equals_the_same_seed_in_a_fresh_env(task):
    kwargs = dict(obs_mode="state", control_mode="pd_ee_delta_pose")

    def episode(env, seed) -> tuple[torch.Tensor, torch.Tensor]:
        obs, _ = env.reset(seed=seed)
        observations, states = [flat(obs)], [env.unwrapped.get_state()]
        for _ in range(8):
            obs, *_ = env.step(moving_action(task))
            observations.append(flat(obs))
            states.append(env.unwrapped.get_state())
        return torch.cat(observations), torch.cat(states)

    used = gym.make(task, **kwargs)
    episode(used, 3)
    episode(used, 4)
    obs, state = episode(used, [5])  # a list of one seed seeds the one env as the int does
    fresh = gym.make(task, **kwargs)
    first_obs, first_state = episode(fresh, 5)
    used.close()
    fresh.close()
    torch.testing.assert_close(obs, first_obs, rtol=0, atol=1e-6)
    torch.testing.assert_close(state, first_state, rtol=0, atol=1e-6, equal_nan=True)  # NaN: no filter memory


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("ft_sensor", [None, FTSensorConfig(lowpass_cutoff_hz=10.0)], ids=["default", "lowpass"])
def test_the_flat_state_round_trip_restores_every_observation(task, ft_sensor):
    # ManiSkill's test_states with the flat vector: set_state(get_state()) then get_obs() gives the observation
    # of the state saved, the F/T reading (and the low-pass filter's memory) included
    kwargs = dict(obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    if ft_sensor is not None:
        kwargs["ft_sensor"] = ft_sensor
    env = gym.make(task, **kwargs)
    base = env.unwrapped
    env.reset(seed=1000)
    for _ in range(4):
        env.step(moving_action(task))
    state = base.get_state()
    before = base.get_obs()
    assert float(before["extra"]["ft_wrench"].abs().max()) > 0, "the test needs a non-zero reading to restore"
    for _ in range(5):
        env.step(-moving_action(task))
    base.set_state(state)
    after = base.get_obs()
    torch.testing.assert_close(after["extra"]["ft_wrench"], before["extra"]["ft_wrench"], rtol=0, atol=1e-6)
    torch.testing.assert_close(flat(after), flat(before), rtol=0, atol=1e-6)
    torch.testing.assert_close(base.get_state(), state, rtol=0, atol=1e-6, equal_nan=True)  # the filter's memory too
    env.close()
