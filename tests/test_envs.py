"""The torchrl env over our tasks: specs check out, rollouts run, ParallelEnv batches on the CPU."""

import functools

import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from bvcf.envs import WRIST, ManiSkillTorchRLEnv, flatten_observation, flatten_state
from bvcf.envs import OBS_KEYS


def test_specs_match_the_data_and_a_rollout_runs():
    env = ManiSkillTorchRLEnv("UR5ePegInsertion-v1", camera_size=32)
    check_env_specs(env)
    rollout = env.rollout(4)
    assert rollout.batch_size == (1, 4)
    assert set(OBS_KEYS) <= set(rollout.keys())
    assert rollout["rgb"].dtype == torch.uint8 and rollout["depth"].dtype == torch.int16
    assert rollout["next", "reward"].shape == (1, 4, 1)
    env.close()


def test_parallel_env_batches_cpu_processes():
    make = functools.partial(ManiSkillTorchRLEnv, "UR5eGrasp-v1", camera_size=32)
    env = ParallelEnv(2, make, mp_start_method="spawn")
    try:
        env.set_seed(0)  # worker i gets seed i
        rollout = env.rollout(3)
        assert rollout.batch_size == (2, 1, 3)  # workers x envs per worker x steps
        assert not torch.equal(rollout["rgb"][0, 0, 0], rollout["rgb"][1, 0, 0])  # different objects and poses
    finally:
        env.close()


def test_without_the_scene_camera_the_wrist_observation_is_the_same():
    """``scene_camera=False`` renders the wrist camera alone; what a policy reads does not change."""
    observations = []
    for scene_camera in (True, False):
        env = ManiSkillTorchRLEnv("UR5eGrasp-v1", camera_size=32, seed=3, scene_camera=scene_camera)
        check_env_specs(env)
        td = env.reset()
        td = env.step(td.set("action", torch.full((1, 7), 0.3)))["next"]
        observations.append(td)
        env.close()
    with_scene, wrist_only = observations
    assert "scene_rgb" in with_scene.keys() and "scene_rgb" not in wrist_only.keys()
    for key in OBS_KEYS:
        torch.testing.assert_close(wrist_only[key], with_scene[key], msg=key)


def test_a_task_with_a_goal_gives_it_in_the_flat_observation():
    obs = dict(sensor_data={WRIST: dict(rgb=torch.zeros(1, 4, 4, 3), depth=torch.zeros(1, 4, 4, 1))},
               sensor_param={WRIST: dict(intrinsic_cv=torch.eye(3)[None], extrinsic_cv=torch.zeros(1, 3, 4))},
               agent=dict(qpos=torch.zeros(1, 8), qvel=torch.zeros(1, 8)),
               extra=dict(tcp_pose=torch.zeros(1, 7), ft_wrench=torch.zeros(1, 6)))
    assert "goal_position" not in flatten_observation(obs)
    obs["extra"]["goal_pos"] = torch.tensor([[0.1, 0.2, 0.02]])
    for flat in (flatten_observation(obs), flatten_state(obs)):
        torch.testing.assert_close(flat["goal_position"], obs["extra"]["goal_pos"])


def test_a_closed_loop_on_the_cpu_runs_the_policy_on_one_thread_and_gives_the_threads_back():
    """torch's idle threads spin on the cores the CPU renderer needs (bvcf.rollout.closed_loop_threads)."""
    from bvcf.rollout import run_episode

    class StillPolicy:
        seen: set = set()

        def reset(self, env_ids=None):
            pass

        def act(self, obs):
            self.seen.add(torch.get_num_threads())
            return obs.select().set("action", torch.zeros(1, 7))

    env = ManiSkillTorchRLEnv("UR5eGrasp-v1", obs_mode="state")
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        policy = StillPolicy()
        success, _, steps = run_episode(env, policy, seed=0)
        assert policy.seen == {1} and steps == env.maniskill_env._max_episode_steps and not success
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
        env.close()
