"""Closed-loop evaluation of a policy on our tasks, with episode recordings.

:func:`run_episode` is the one rollout loop (training's evaluation and the
web app's live mode use it): reset with a seed, ``policy.act`` on each
observation, step, until the episode ends; it can feed an
:class:`bvcf.data.recording.EpisodeRecorder` as it goes.
:func:`evaluate_policy` runs held-out seeds and reports the success rate.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Optional

import torch
from tqdm import tqdm

from bvcf.data.recording import EpisodeRecorder, Recording, recording_name


def run_episode(env, policy, seed: int, device: str = "cpu", recorder: Optional[EpisodeRecorder] = None,
                on_step: Optional[Callable[[int], None]] = None, should_stop: Optional[Callable[[], bool]] = None):
    """One episode of ``policy`` on a :class:`bvcf.envs.ManiSkillTorchRLEnv` from ``seed``.

    Returns (success, steps to first success or None, steps run). ``on_step(t)`` is called after each
    recorded step; ``should_stop()`` ends the episode early when it returns True."""
    env.set_seed(seed)
    td = env.reset()
    policy.reset()
    if recorder is not None:
        recorder.start()
    max_steps = env.maniskill_env._max_episode_steps
    first_success = None
    steps = 0
    with torch.no_grad():
        for t in range(max_steps):
            out = policy.act(td.to(device)).to(env.device)
            td["action"] = out["action"]
            result = env.step(td)["next"]
            steps = t + 1
            if recorder is not None:
                recorder.record(td, out, out["action"], result["success"])
            if on_step is not None:
                on_step(t)
            if first_success is None and bool(result["success"].any()):
                first_success = t + 1
            td = result.exclude("done", "terminated", "truncated", "reward")
            if bool(result["done"].all()) or (should_stop is not None and should_stop()):
                break
    return first_success is not None, first_success, steps


def evaluate_policy(policy, task: str, episodes: int, seed_start: int, camera_size: int, device: str = "cpu",
                    progress: bool = True, record_dir: Optional[Path] = None, meta: Optional[dict] = None,
                    disturbance: Optional[str] = None, image_stride: int = 5) -> dict:
    """Success rate of ``policy`` over ``episodes`` seeds from ``seed_start`` (the task's default disturbance
    unless one is given). With ``record_dir``, each episode's :class:`Recording` is written there."""
    from bvcf.envs import ManiSkillTorchRLEnv

    env = ManiSkillTorchRLEnv(task, camera_size=camera_size, seed=seed_start, disturbance=disturbance)
    level = disturbance or env.maniskill_env.unwrapped.default_disturbance
    successes, times = [], []
    policy.eval()
    for k in tqdm(range(episodes), desc="evaluate", leave=False, disable=not progress):
        seed = seed_start + k
        recorder = None
        if record_dir is not None:
            recorder = EpisodeRecorder(env, dict(meta or {}, task=task, disturbance=level, seed=seed),
                                       image_stride=image_stride)
        success, first, _ = run_episode(env, policy, seed, device, recorder)
        successes.append(success)
        if first is not None:
            times.append(first)
        if recorder is not None:
            recording: Recording = recorder.finish()
            method = recording.meta.get("method", "policy")
            recording.save(Path(record_dir) / recording_name(method, task, level, seed))
    env.close()
    policy.train()
    rate = sum(successes) / len(successes)
    return dict(success_rate=rate, successes=sum(successes), episodes=len(successes),
                mean_steps_to_success=(sum(times) / len(times)) if times else math.nan)
