"""The env_steps section: env steps/s of each task next to PickCube-v1 in the same obs mode."""

from __future__ import annotations

import time

import gymnasium as gym

import bvcf  # noqa: F401
from bvcf.tasks import TASK_IDS


def env_steps_per_second(env_id: str, obs_mode: str, steps: int, num_envs: int, sim_backend: str,
                         **kwargs) -> float:
    env = gym.make(env_id, obs_mode=obs_mode, num_envs=num_envs, sim_backend=sim_backend, **kwargs)
    env.action_space.seed(0)
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    start = time.perf_counter()
    for i in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if num_envs == 1 and bool((terminated | truncated).any()):
            env.reset(seed=i + 1)
    elapsed = time.perf_counter() - start
    env.close()
    return steps * num_envs / elapsed


def bench_env_steps(resolution: int = 128, steps: int = 200, num_envs: int = 1,
                    sim_backend: str = "physx_cpu") -> dict[str, float]:
    results: dict[str, float] = {}
    print(f"\n== env_steps: steps/s, random actions, {steps} steps x {num_envs} envs, {sim_backend}, "
          f"cameras {resolution}x{resolution} ==")
    print(f"{'task':<24}{'obs':>7}{'steps/s':>10}{'x PickCube':>12}")
    for obs_mode in ("state", "rgbd"):
        camera = dict(sensor_configs=dict(width=resolution, height=resolution))
        baseline = env_steps_per_second("PickCube-v1", obs_mode, steps, num_envs, sim_backend, **camera)
        print(f"{'PickCube-v1 (Panda)':<24}{obs_mode:>7}{baseline:>10.1f}{1.0:>12.2f}")
        results[f"PickCube-v1/{obs_mode}"] = baseline
        for task in TASK_IDS:
            rate = env_steps_per_second(task, obs_mode, steps, num_envs, sim_backend,
                                        camera_width=resolution, camera_height=resolution)
            results[f"{task}/{obs_mode}"] = rate
            print(f"{task:<24}{obs_mode:>7}{rate:>10.1f}{rate / baseline:>12.2f}")
    return results
