"""Rollouts: the one loop every closed-loop run goes through, and the one way an episode is recorded.

:func:`run_episode` (reset with a seed, ``policy.act`` on each observation, step, until the episode ends)
serves training's evaluation, the evaluation harness (:mod:`bvcf.evaluate`), DAgger's rollouts, the web
app's live mode and the benchmarks. :func:`record_episode` runs one with an
:class:`bvcf.data.recording.EpisodeRecorder` and saves the :class:`bvcf.data.recording.Recording` under its
one name (``recording_name``, at the level :func:`level_name` gives). :func:`evaluate_policy` runs held-out
seeds and reports the success rate. :class:`PrivilegedExpertPolicy` puts a task's scripted expert behind the
policy interface.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Optional

import torch
from tensordict import TensorDict
from tqdm import tqdm

from bvcf.data.recording import EpisodeRecorder, recording_name
from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.tasks.experts import EXPERTS


class PrivilegedExpertPolicy:
    """The task's scripted expert (:mod:`bvcf.tasks.experts`) behind the policy interface: it ignores the
    observation and acts on the true state of ``env`` (a :class:`bvcf.envs.ManiSkillTorchRLEnv`)."""

    def __init__(self, env):
        self.expert = EXPERTS[env.task](env.maniskill_env)

    def reset(self, env_ids=None) -> None:
        self.expert.reset(env_ids)

    def act(self, obs):
        return TensorDict(action=self.expert.act().to(obs.device), batch_size=obs.batch_size)

    def eval(self):
        return self


@contextmanager
def closed_loop_threads(device: str):
    """torch on one intra-op thread for a closed loop on the CPU, as it was before afterwards. Batch-1
    inference gains little from more threads, and torch's idle threads spin-wait on the cores that the CPU
    renderer (lavapipe) draws the next observation with: on two cores the grasp closed loop at 128 x 128 ran
    93.5 steps/s on one thread against 79.9 on two (the env's step 5.6 ms against 8.1, ``act`` the same)."""
    if not str(device).startswith("cpu"):
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def run_episode(env, policy, seed: int, device: str = "cpu", recorder: Optional[EpisodeRecorder] = None,
                on_step: Optional[Callable[[int], None]] = None, should_stop: Optional[Callable[[], bool]] = None,
                timings: Optional[dict] = None, positions: Optional[list] = None):
    """One episode of ``policy`` on a :class:`bvcf.envs.ManiSkillTorchRLEnv` from ``seed``.

    Returns (success, steps to first success or None, steps run). ``on_step(t)`` is called after each
    recorded step; ``should_stop()`` ends the episode early when it returns True. ``timings``, when given,
    gains ``policy_s`` (in ``act``) and ``record_s`` (in the recorder), seconds summed over the episode;
    ``positions`` receives the TCP position (3,) before each step's action."""
    policy_s = record_s = 0.0
    env.set_seed(seed)
    td = env.reset()
    policy.reset()
    if recorder is not None:
        recorder.start()
    max_steps = env.maniskill_env._max_episode_steps
    first_success = None
    steps = 0
    with torch.no_grad(), closed_loop_threads(device):
        for t in range(max_steps):
            if positions is not None:
                positions.append(td["tcp_pose"][0, :3].cpu().numpy().copy())
            start = time.perf_counter()
            out = policy.act(td.to(device)).to(env.device)
            policy_s += time.perf_counter() - start
            td["action"] = out["action"]
            result = env.step(td)["next"]
            steps = t + 1
            if recorder is not None:
                start = time.perf_counter()
                recorder.record(td, out, out["action"], result["success"])
                record_s += time.perf_counter() - start
            if on_step is not None:
                on_step(t)
            if first_success is None and bool(result["success"].any()):
                first_success = t + 1
            td = result.exclude("done", "terminated", "truncated", "reward")
            if bool(result["done"].all()) or (should_stop is not None and should_stop()):
                break
    if timings is not None:
        timings["policy_s"] = timings.get("policy_s", 0.0) + policy_s
        timings["record_s"] = timings.get("record_s", 0.0) + record_s
    return first_success is not None, first_success, steps


def level_name(env, disturbance: Optional[str]) -> str:
    """The disturbance level an episode ran at: the one asked for, else the task's default."""
    return disturbance or env.maniskill_env.unwrapped.default_disturbance


def record_episode(env, policy, seed: int, folder: Path, meta: dict, disturbance: Optional[str] = None,
                   image_stride: int = 5, device: str = "cpu", on_step: Optional[Callable] = None,
                   should_stop: Optional[Callable[[], bool]] = None, timings: Optional[dict] = None,
                   positions: Optional[list] = None, recorder: Optional[EpisodeRecorder] = None):
    """:func:`run_episode` with its :class:`Recording` saved under ``folder`` as
    ``recording_name(method, task, level, seed)`` (``meta`` holds ``method`` and ``task``; the level is
    :func:`level_name`'s). Returns (success, steps to first success or None, steps run, the recording's path,
    the env's last info). ``recorder``: one made beforehand (to show the recording while it runs)."""
    level = level_name(env, disturbance)
    if recorder is None:
        recorder = EpisodeRecorder(env, dict(meta, disturbance=level, seed=seed), image_stride=image_stride)
    success, first, steps = run_episode(env, policy, seed, device, recorder, on_step, should_stop, timings,
                                        positions)
    info = env.maniskill_env.unwrapped.get_info()
    path = Path(folder) / recording_name(meta.get("method", "policy"), meta["task"], level, seed)
    recorder.finish(info).save(path)
    return success, first, steps, path, info


def evaluate_policy(policy, task: str, episodes: int, seed_start: int, camera_size: int, device: str = "cpu",
                    progress: bool = True, record_dir: Optional[Path] = None, meta: Optional[dict] = None,
                    disturbance: Optional[str] = None, image_stride: int = 5,
                    task_options: Optional[dict] = None) -> dict:
    """Success rate of ``policy`` over ``episodes`` seeds from ``seed_start`` (the task's default disturbance
    unless one is given; ``task_options``: gym.make kwargs of a narrowed setting). With ``record_dir``, each
    episode's :class:`Recording` is written there."""
    env = ManiSkillTorchRLEnv(task, camera_size=camera_size, seed=seed_start, disturbance=disturbance,
                              scene_camera=record_dir is not None, **(task_options or {}))
    successes, times = [], []
    policy.eval()
    for k in tqdm(range(episodes), desc="evaluate", leave=False, disable=not progress):
        seed = seed_start + k
        if record_dir is not None:
            success, first, *_ = record_episode(env, policy, seed, record_dir, dict(meta or {}, task=task),
                                                disturbance, image_stride, device)
        else:
            success, first, _ = run_episode(env, policy, seed, device)
        successes.append(success)
        if first is not None:
            times.append(first)
    env.close()
    policy.train()
    rate = sum(successes) / len(successes)
    return dict(success_rate=rate, successes=sum(successes), episodes=len(successes),
                mean_steps_to_success=(sum(times) / len(times)) if times else math.nan)
