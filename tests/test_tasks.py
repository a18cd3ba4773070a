"""The three tasks: every obs mode steps without NaN, seeding, success for the expert only, metrics."""

import gymnasium as gym
import pytest
import torch

import bvcf  # noqa: F401
from bvcf.tasks import TASK_IDS
from bvcf.tasks.experts import EXPERTS
from bvcf.tasks.grasp import OBJECTS


def _leaves(tree):
    stack, leaves = [tree], []
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            stack.extend(node.values())
        else:
            leaves.append(node)
    return leaves


@pytest.mark.parametrize("obs_mode", ["state", "rgbd", "pointcloud"])
@pytest.mark.parametrize("task", TASK_IDS)
def test_steps_with_random_actions_without_nan(task, obs_mode):
    env = gym.make(task, obs_mode=obs_mode, camera_width=32, camera_height=32, disturbance="strong")
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert torch.isfinite(reward).all()
    metrics = {k: v for k, v in info.items() if k != "completion_time"}  # nan until success, by definition
    for leaf in _leaves(obs) + _leaves(metrics):
        if isinstance(leaf, torch.Tensor) and leaf.is_floating_point():
            assert torch.isfinite(leaf).all()
    if obs_mode == "rgbd":
        camera = obs["sensor_data"]["wrist_camera"]
        assert camera["rgb"].dtype == torch.uint8 and camera["depth"].dtype == torch.int16
        assert set(obs["sensor_param"]["scene_camera"]) >= {"intrinsic_cv", "extrinsic_cv", "cam2world_gl"}
        assert obs["extra"]["ft_wrench"].shape == (1, 6)
    env.close()


@pytest.mark.parametrize("task", TASK_IDS)
def test_same_seed_same_start_different_seed_differs(task):
    env = gym.make(task, obs_mode="rgbd", camera_width=32, camera_height=32, disturbance="moderate")
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    for a, b in zip(_leaves(first), _leaves(again)):
        torch.testing.assert_close(a, b)
    assert not torch.equal(first["sensor_data"]["scene_camera"]["rgb"], other["sensor_data"]["scene_camera"]["rgb"])
    assert not torch.equal(first["agent"]["qpos"], other["agent"]["qpos"]) or \
        not torch.equal(first["sensor_data"]["scene_camera"]["depth"], other["sensor_data"]["scene_camera"]["depth"])
    env.close()


def run_episode(env, policy, seed, steps):
    env.reset(seed=seed)
    for _ in range(steps):
        _, reward, _, _, info = env.step(policy())
        if bool(info["success"][0]):
            break
    return info


@pytest.mark.parametrize("task", TASK_IDS)
def test_expert_succeeds_and_zero_action_does_not(task):
    env = gym.make(task, obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    expert = EXPERTS[task](env)
    expert.reset()
    info = run_episode(env, expert.act, seed=1, steps=400)
    assert bool(info["success"][0])
    assert 0 < float(info["completion_time"][0]) <= 20.0
    expert_error = float(info["path_deviation"][0])

    zero = torch.zeros(1, env.action_space.shape[-1])
    info = run_episode(env, lambda: zero, seed=1, steps=40)
    assert not bool(info["success"][0]) and torch.isnan(info["completion_time"]).all()
    wander = torch.zeros(1, env.action_space.shape[-1])
    wander[0, 1] = 0.5  # 5 cm a step sideways, off any reference path
    info = run_episode(env, lambda: wander, seed=1, steps=6)
    assert float(info["path_deviation"][0]) > expert_error + 20.0
    env.close()


def test_grasp_seeds_cover_several_shapes():
    env = gym.make("UR5eGrasp-v1", obs_mode="state")
    names = set()
    for seed in range(12):
        env.reset(seed=seed)
        names.add(env.unwrapped.object_specs[0].name)
    assert len(names) >= 4 and names <= {o.name for o in OBJECTS}
    env.close()


def test_dynamic_ops_is_disturbed_by_default_and_counts_subgoals():
    env = gym.make("UR5eDynamicOps-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    assert env.unwrapped.disturbance.light_intensity_range > 0 and env.unwrapped.disturbance.push_rate_hz > 0
    expert = EXPERTS["UR5eDynamicOps-v1"](env)
    env.reset(seed=0)
    expert.reset()
    done = []
    for _ in range(400):
        obs, reward, _, _, info = env.step(expert.act())
        done.append(int(info["subgoals_done"][0]))
        if bool(info["success"][0]):
            break
    assert done == sorted(done) and done[-1] == 3 and {1, 2} <= set(done)
    assert float(reward[0]) == pytest.approx(1.0)  # normalized dense reward at success
    env.close()


def test_unknown_task_id_lists_ours():
    from bvcf.tasks import make_task

    with pytest.raises(ValueError, match="UR5eGrasp-v1, UR5ePegInsertion-v1, UR5eDynamicOps-v1"):
        make_task("UR5eGrap-v1")


def test_paper_resolution_works():
    env = gym.make("UR5ePegInsertion-v1", obs_mode="rgbd", camera_width=1280, camera_height=720)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(env.unwrapped.hold_action())
    for uid in ("wrist_camera", "scene_camera"):
        assert obs["sensor_data"][uid]["rgb"].shape == (1, 720, 1280, 3)
        assert obs["sensor_data"][uid]["depth"].shape == (1, 720, 1280, 1)
    assert (obs["sensor_data"]["scene_camera"]["depth"] > 0).float().mean() > 0.3  # table and floor in view
    env.close()


def test_expert_recovers_from_noise_on_its_approach():
    from bvcf.tasks.experts import run_expert_episode

    env = gym.make("UR5eGrasp-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    expert = EXPERTS["UR5eGrasp-v1"](env)
    clean = run_expert_episode(env, expert, seed=2)
    noisy = run_expert_episode(env, expert, seed=2, action_noise=0.05)
    assert bool(clean["success"][0]) and bool(noisy["success"][0])
    assert float(noisy["path_deviation"][0]) > float(clean["path_deviation"][0])
    env.close()


def test_yaw_noise_leaves_the_held_peg_a_turn_to_make_near_the_hole_and_the_expert_makes_it():
    """Insertion starts holding, so the translation noise never acts: without yaw noise the expert's last
    commands turn nothing (the peg arrives turned right); with it, the executed turns differ from the clean
    labels, the labels still turn near the hole, and the expert inserts."""
    from bvcf.tasks.experts import run_expert_episode

    env = gym.make("UR5ePegInsertion-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    expert = EXPERTS["UR5ePegInsertion-v1"](env)
    last_turns = {}
    for yaw_noise in (0.0, 0.2):
        labels, executed = [], []
        original_step = env.step

        def step(action, executed=executed):
            executed.append(action.clone())
            return original_step(action)

        env.step = step
        info = run_expert_episode(env, expert, seed=3, action_noise=0.05, labels=labels, yaw_noise=yaw_noise)
        env.step = original_step
        assert bool(info["success"][0])
        labels, executed = torch.cat(labels), torch.cat(executed)
        assert torch.equal(labels[:, :3], executed[:, :3])  # held from the start: no translation noise
        assert torch.equal(labels[:, 5], executed[:, 5]) == (yaw_noise == 0)
        last_turns[yaw_noise] = float(labels[-5:, 5].abs().max())
    assert last_turns[0.0] < 0.01 < last_turns[0.2]
    env.close()


def test_scene_rebuilds_on_the_cpu_run_the_full_garbage_collection_only_now_and_then(monkeypatch):
    """A full collection on every per-episode rebuild was most of a reset's time; it still runs every
    FULL_COLLECTION_EVERY rebuilds, so dropped scenes do not pile up."""
    import types

    import gymnasium as gym
    import mani_skill.envs.sapien_env as sapien_env

    import bvcf  # noqa: F401
    from bvcf.tasks.base import FULL_COLLECTION_EVERY

    calls = []
    monkeypatch.setattr(sapien_env, "gc", types.SimpleNamespace(collect=lambda *a, **k: calls.append(1) or 0))
    env = gym.make("UR5eGrasp-v1", obs_mode="state", control_mode="pd_ee_delta_pose")
    for seed in range(2 * FULL_COLLECTION_EVERY):
        env.reset(seed=seed)  # one object per episode: the scene is rebuilt at every reset
    env.close()
    assert 1 <= len(calls) <= 3, len(calls)
