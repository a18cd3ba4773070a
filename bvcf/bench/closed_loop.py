"""The closed_loop section: sim + render + BVCF in one loop, next to the bare env and the policy alone."""

from __future__ import annotations

import time

import torch

from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.model.policy import BVCFPolicy
from bvcf.rollout import run_episode

from .env_steps import env_steps_per_second


def bench_closed_loop(resolution: int = 128, steps: int = 200) -> dict[str, float]:
    task = "UR5eGrasp-v1"
    print(f"\n== closed_loop: {task}, one env, rgbd {resolution}x{resolution}, BVCF on the wrist camera's "
          f"images, {torch.get_num_threads()} threads ==")
    bare = env_steps_per_second(task, "rgbd", steps, 1, "physx_cpu", camera_width=resolution,
                                camera_height=resolution)
    torch.manual_seed(0)
    policy = BVCFPolicy().eval()
    env = ManiSkillTorchRLEnv(task, camera_size=resolution, seed=0)

    done, wall, timings, seed = 0, 0.0, {}, 0
    run_episode(env, policy, seed, timings={})  # warm-up
    while done < steps:
        seed += 1
        start = time.perf_counter()
        _, _, ran = run_episode(env, policy, seed, timings=timings)
        wall += time.perf_counter() - start
        done += ran
    env.close()
    closed = done / wall
    policy_hz = done / timings["policy_s"]
    print(f"{'closed loop steps/s':<28}{closed:>8.1f}")
    print(f"{'bare env steps/s (random)':<28}{bare:>8.1f}   closed loop x{closed / bare:.2f}")
    print(f"{'policy act Hz (in the loop)':<28}{policy_hz:>8.1f}   share of the loop's time "
          f"{timings['policy_s'] / wall:.0%}")
    print(f"target: >= 100 closed-loop steps/s  ->  measured {closed:.0f}")
    return dict(closed_loop_steps_per_s=closed, env_steps_per_s=bare, policy_hz=policy_hz)
