"""The closed_loop section: sim + render + BVCF in one loop, next to the bare env and the policy alone."""

from __future__ import annotations

import time

import torch

from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.model.policy import BVCFPolicy
from bvcf.rollout import run_episode

from .env_steps import env_steps_per_second
from .timing import compiled_copy


def closed_loop_rate(policy, task: str, resolution: int, steps: int, scene_camera: bool) -> tuple[float, float, float]:
    """(closed-loop steps/s, the policy's share of the loop's time, its act Hz in the loop) over whole episodes
    of at least ``steps``."""
    env = ManiSkillTorchRLEnv(task, camera_size=resolution, seed=0, scene_camera=scene_camera)
    done, wall, timings, seed = 0, 0.0, {}, 0
    run_episode(env, policy, seed, timings={})  # warm-up
    while done < steps:
        seed += 1
        start = time.perf_counter()
        _, _, ran = run_episode(env, policy, seed, timings=timings)
        wall += time.perf_counter() - start
        done += ran
    env.close()
    return done / wall, timings["policy_s"] / wall, done / timings["policy_s"]


def bench_closed_loop(resolution: int = 128, steps: int = 200) -> dict[str, float]:
    task = "UR5eGrasp-v1"
    print(f"\n== closed_loop: {task}, one env, rgbd {resolution}x{resolution}, BVCF on the wrist camera's "
          f"images, the policy on 1 thread in the loop (bvcf.rollout.closed_loop_threads; "
          f"{torch.get_num_threads()} outside it) ==")
    cameras = dict(camera_width=resolution, camera_height=resolution)
    bare = env_steps_per_second(task, "rgbd", steps, 1, "physx_cpu", **cameras)
    bare_wrist = env_steps_per_second(task, "rgbd", steps, 1, "physx_cpu", scene_camera=False, **cameras)
    torch.manual_seed(0)
    policy = BVCFPolicy().eval()
    both, *_ = closed_loop_rate(policy, task, resolution, steps, scene_camera=True)
    closed, share, policy_hz = closed_loop_rate(policy, task, resolution, steps, scene_camera=False)
    compiled = compiled_copy(policy)
    if compiled is not None:
        fast, fast_share, fast_hz = closed_loop_rate(compiled, task, resolution, steps, scene_camera=False)
    print(f"{'closed loop steps/s':<40}{closed:>8.1f}   the wrist camera rendered (what BVCF reads)")
    print(f"{'  with the scene camera too':<40}{both:>8.1f}   x{closed / both:.2f} without it")
    print(f"{'bare env steps/s (random), wrist only':<40}{bare_wrist:>8.1f}   closed loop x{closed / bare_wrist:.2f}")
    print(f"{'bare env steps/s (random), both':<40}{bare:>8.1f}")
    print(f"{'policy act Hz (in the loop)':<40}{policy_hz:>8.1f}   share of the loop's time {share:.0%}")
    results = dict(closed_loop_steps_per_s=closed, closed_loop_with_scene_camera=both, env_steps_per_s=bare,
                   env_steps_wrist_only=bare_wrist, policy_hz=policy_hz, policy_share=share)
    compiled_rate = ""
    if compiled is not None:
        print(f"{'closed loop, compiled policy':<40}{fast:>8.1f}   x{fast / closed:.2f} eager; act {fast_hz:.0f} Hz "
              f"in the loop, share {fast_share:.0%}")
        results.update(closed_loop_compiled=fast, policy_hz_compiled=fast_hz)
        compiled_rate = f", compiled policy {fast:.0f}"
    print(f"target: >= 100 closed-loop steps/s  ->  measured {closed:.0f} eager{compiled_rate}")
    return results
