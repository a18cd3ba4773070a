"""The GPU-batched path (physx_cuda, 16 envs): the three tasks, the F/T sensor, the disturbance driver and the torchrl
env. ``pytest -m gpu``; every test here is skipped on a machine without CUDA."""

import pytest
import torch

import bvcf  # noqa: F401

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU for physx_cuda")]

TASKS = ("UR5eGrasp-v1", "UR5ePegInsertion-v1", "UR5eDynamicOps-v1")
NUM_ENVS = 16


@pytest.mark.parametrize("task", TASKS)
def test_each_task_steps_batched_on_the_gpu_with_its_experts_and_disturbances(task):
    from bvcf.tasks import make_task
    from bvcf.tasks.experts import EXPERTS

    env = make_task(task, num_envs=NUM_ENVS, sim_backend="physx_cuda", obs_mode="state_dict",
                    control_mode="pd_ee_delta_pose", disturbance="moderate")
    obs, _ = env.reset(seed=list(range(NUM_ENVS)))
    assert obs["extra"]["ft_wrench"].shape == (NUM_ENVS, 6) and obs["extra"]["ft_wrench"].is_cuda
    expert = EXPERTS[task](env)
    for _ in range(30):
        obs, reward, terminated, truncated, info = env.step(expert.act())
    for key in ("qpos", "qvel"):
        assert torch.isfinite(obs["agent"][key]).all()
    assert torch.isfinite(obs["extra"]["ft_wrench"]).all() and bool((obs["extra"]["ft_wrench"] != 0).any())
    assert reward.shape == (NUM_ENVS,) and info["success"].shape == (NUM_ENVS,)
    env.close()


def test_the_torchrl_env_batches_rgbd_on_the_gpu():
    from bvcf.envs import ManiSkillTorchRLEnv

    env = ManiSkillTorchRLEnv("UR5eGrasp-v1", num_envs=NUM_ENVS, camera_size=64, sim_backend="physx_cuda", seed=0)
    td = env.reset()
    assert td["rgb"].shape == (NUM_ENVS, 64, 64, 3) and td["ft_wrench"].shape == (NUM_ENVS, 6)
    td["action"] = torch.zeros(NUM_ENVS, 7, device=env.device)
    out = env.step(td)["next"]
    assert out["reward"].shape == (NUM_ENVS, 1) and bool(torch.isfinite(out["qpos"]).all())
    env.close()


def test_batched_evaluation_runs_waves_of_seeds_on_the_gpu():
    from bvcf.batched_rollout import EnvSpec, run_episodes
    from bvcf.rollout import PrivilegedExpertPolicy

    seeds = list(range(90000, 90000 + NUM_ENVS + 3))  # one full wave and a padded one
    spec = EnvSpec("UR5eGrasp-v1", 64, sim_backend="physx_cuda")
    results = list(run_episodes(spec, seeds, env_policy=PrivilegedExpertPolicy, num_envs=NUM_ENVS, device="cuda"))
    assert [r.seed for r in results] == seeds
    assert all(r.steps == len(r.positions) > 0 for r in results)
    assert sum(r.success for r in results) >= 0.9 * len(seeds)  # the expert solves the task on the GPU too
