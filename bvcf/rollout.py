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


class EpisodeStepper:
    """The env side of one episode on a :class:`bvcf.envs.ManiSkillTorchRLEnv`, a step at a time: reset with a
    seed, step the action a policy gave, note the first success, end at ``done`` or the time limit. The policy
    acts elsewhere: in :func:`run_episode`'s loop, or batched over several envs (:mod:`bvcf.batched_rollout`),
    so every path runs an episode through the same code.

    ``recorder`` records each step; ``positions`` receives the TCP position (3,) before each step's action.
    After :meth:`begin`, ``obs`` is the observation the policy acts on next; ``steps``, ``first_success``
    (steps to the first success or None), ``done`` and ``record_s`` (seconds in the recorder) describe the
    episode so far."""

    def __init__(self, env, recorder: Optional[EpisodeRecorder] = None, positions: Optional[list] = None):
        self.env, self.recorder, self.positions = env, recorder, positions
        self.max_steps = env.maniskill_env._max_episode_steps

    def begin(self, seed: int) -> TensorDict:
        self.env.set_seed(seed)
        self.obs = self.env.reset()
        if self.recorder is not None:
            self.recorder.start()
        self.steps, self.first_success, self.done, self.record_s = 0, None, False, 0.0
        return self.obs

    def step(self, out: TensorDict) -> bool:
        """Apply ``out["action"]`` (the policy's output for :attr:`obs`); returns whether the episode ended."""
        td = self.obs
        if self.positions is not None:
            self.positions.append(td["tcp_pose"][0, :3].cpu().numpy().copy())
        td["action"] = out["action"]
        result = self.env.step(td)["next"]
        self.steps += 1
        if self.recorder is not None:
            start = time.perf_counter()
            self.recorder.record(td, out, out["action"], result["success"])
            self.record_s += time.perf_counter() - start
        if self.first_success is None and bool(result["success"].any()):
            self.first_success = self.steps
        self.obs = result.exclude("done", "terminated", "truncated", "reward")
        self.done = bool(result["done"].all()) or self.steps >= self.max_steps
        return self.done


def run_episode(env, policy, seed: int, device: str = "cpu", recorder: Optional[EpisodeRecorder] = None,
                on_step: Optional[Callable[[int], None]] = None, should_stop: Optional[Callable[[], bool]] = None,
                timings: Optional[dict] = None, positions: Optional[list] = None,
                on_observation: Optional[Callable[[int, TensorDict], None]] = None):
    """One episode of ``policy`` on a :class:`bvcf.envs.ManiSkillTorchRLEnv` from ``seed``.

    Returns (success, steps to first success or None, steps run). ``on_step(t)`` is called after each
    recorded step; ``should_stop()`` ends the episode early when it returns True. ``timings``, when given,
    gains ``policy_s`` (in ``act``) and ``record_s`` (in the recorder), seconds summed over the episode;
    ``positions`` receives the TCP position (3,) before each step's action; ``on_observation(t, obs)`` is
    called with each step's observation before the policy acts on it (a video's frames)."""
    policy_s = 0.0
    stepper = EpisodeStepper(env, recorder, positions)
    td = stepper.begin(seed)
    policy.reset()
    with torch.no_grad(), closed_loop_threads(device):
        while not stepper.done:
            if on_observation is not None:
                on_observation(stepper.steps, td)
            start = time.perf_counter()
            out = policy.act(td.to(device)).to(env.device)
            policy_s += time.perf_counter() - start
            stepper.step(out)
            td = stepper.obs
            if on_step is not None:
                on_step(stepper.steps - 1)
            if should_stop is not None and should_stop():
                break
    if timings is not None:
        timings["policy_s"] = timings.get("policy_s", 0.0) + policy_s
        timings["record_s"] = timings.get("record_s", 0.0) + stepper.record_s
    return stepper.first_success is not None, stepper.first_success, stepper.steps


def level_name(env, disturbance: Optional[str]) -> str:
    """The disturbance level an episode ran at: the one asked for, else the task's default."""
    return disturbance or env.maniskill_env.unwrapped.default_disturbance


def record_episode(env, policy, seed: int, folder: Path, meta: dict, disturbance: Optional[str] = None,
                   image_stride: int = 5, device: str = "cpu", on_step: Optional[Callable] = None,
                   should_stop: Optional[Callable[[], bool]] = None, timings: Optional[dict] = None,
                   positions: Optional[list] = None, recorder: Optional[EpisodeRecorder] = None,
                   on_observation: Optional[Callable[[int, TensorDict], None]] = None):
    """:func:`run_episode` with its :class:`Recording` saved under ``folder`` as
    ``recording_name(method, task, level, seed)`` (``meta`` holds ``method`` and ``task``; the level is
    :func:`level_name`'s). Returns (success, steps to first success or None, steps run, the recording's path,
    the env's last info). ``recorder``: one made beforehand (to show the recording while it runs)."""
    level = level_name(env, disturbance)
    if recorder is None:
        recorder = EpisodeRecorder(env, dict(meta, disturbance=level, seed=seed), image_stride=image_stride)
    success, first, steps = run_episode(env, policy, seed, device, recorder, on_step, should_stop, timings,
                                        positions, on_observation)
    info = env.maniskill_env.unwrapped.get_info()
    path = Path(folder) / recording_name(meta.get("method", "policy"), meta["task"], level, seed)
    recorder.finish(info).save(path)
    return success, first, steps, path, info


_WORKER: dict = {}
"""what an evaluation worker process holds: its copy of the policy and its env"""


def _start_worker(policy, task: str, camera_size: int, disturbance: Optional[str], scene_camera: bool,
                  task_options: Optional[dict]) -> None:
    torch.set_num_threads(1)
    policy.eval()
    _WORKER.update(policy=policy, env=ManiSkillTorchRLEnv(task, camera_size=camera_size, disturbance=disturbance,
                                                          scene_camera=scene_camera, **(task_options or {})))


def _evaluate_seed(job: tuple) -> tuple[bool, Optional[int]]:
    return _episode_outcome(_WORKER["env"], _WORKER["policy"], *job)


def _episode_outcome(env, policy, seed: int, task: str, device: str, record_dir: Optional[Path], meta: Optional[dict],
                     disturbance: Optional[str], image_stride: int,
                     task_options: Optional[dict]) -> tuple[bool, Optional[int]]:
    """(success, steps to the first success or None) of one seed's episode, recorded where ``record_dir`` is
    given."""
    if record_dir is None:
        success, first, _ = run_episode(env, policy, seed, device)
        return success, first
    setting = dict(setting=task_options) if task_options else {}  # bvcf.replay makes the episode again
    success, first, *_ = record_episode(env, policy, seed, record_dir, dict(meta or {}, task=task, **setting),
                                        disturbance, image_stride, device)
    return success, first


def evaluate_policy(policy, task: str, episodes: int, seed_start: int, camera_size: int, device: str = "cpu",
                    progress: bool = True, record_dir: Optional[Path] = None, meta: Optional[dict] = None,
                    disturbance: Optional[str] = None, image_stride: int = 5,
                    task_options: Optional[dict] = None, workers: int = 1) -> dict:
    """Success rate of ``policy`` over ``episodes`` seeds from ``seed_start`` (the task's default disturbance
    unless one is given; ``task_options``: gym.make kwargs of a narrowed setting). With ``record_dir``, each
    episode's :class:`Recording` is written there. ``workers`` > 1: the seeds' episodes run in that many
    spawned processes, each with a copy of the policy and an env of its own; each episode is the one a single
    process runs (the closed loop is on one thread either way, :func:`closed_loop_threads`); the processes
    import the caller's main module again, so a script calls this under ``if __name__ == "__main__":``."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    seeds = range(seed_start, seed_start + episodes)
    jobs = [(seed, task, device, record_dir, meta, disturbance, image_stride, task_options) for seed in seeds]
    bar = dict(total=episodes, desc="evaluate", leave=False, disable=not progress)
    policy.eval()
    if workers > 1 and episodes > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, episodes), mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_start_worker,
                                 initargs=(policy, task, camera_size, disturbance, record_dir is not None,
                                           task_options)) as pool:
            outcomes = list(tqdm(pool.map(_evaluate_seed, jobs), **bar))
    else:
        env = ManiSkillTorchRLEnv(task, camera_size=camera_size, seed=seed_start, disturbance=disturbance,
                                  scene_camera=record_dir is not None, **(task_options or {}))
        outcomes = [_episode_outcome(env, policy, *job) for job in tqdm(jobs, **bar)]
        env.close()
    policy.train()
    successes = [success for success, _ in outcomes]
    times = [first for _, first in outcomes if first is not None]
    rate = sum(successes) / len(successes)
    return dict(success_rate=rate, successes=sum(successes), episodes=len(successes),
                mean_steps_to_success=(sum(times) / len(times)) if times else math.nan)
