"""Many seeds' episodes of one policy, side by side: what ``bvcf.evaluate --num-envs N`` runs.

:func:`run_episodes` yields one :class:`EpisodeResult` per seed, in the order the episodes end.

- ``num_envs=1``: the episodes run one after another in this process.
- CPU, ``num_envs=N > 1``: N worker processes each hold one env (ManiSkill's CPU simulation holds one scene
  per process) and step it with the same :class:`bvcf.rollout.EpisodeStepper`, while the policy acts here,
  one copy of it per worker on a batch of one; a worker whose episode ends starts the next seed with its copy
  reset. A seed's episode is exactly the one the single-env path runs: the same env, reset with the same seed,
  stepped by the same policy's batch-1 action for the same observation.
- ``physx_cuda``: one env holds N sub-scenes, reset together with a seed each; a wave of N seeds runs until
  every one has ended. ManiSkill seeds a GPU scene's torch randomness from the wave's first seed, so GPU
  episodes are not the CPU episodes of the same seeds.

A policy that acts on the true state (the privileged expert) is built next to its env, in the worker,
from ``env_policy`` (a picklable callable ``env -> policy``).
"""

from __future__ import annotations

import copy
import multiprocessing
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Union

import numpy as np
import torch
from tensordict import TensorDict

from bvcf.data.recording import EpisodeRecorder, recording_name
from bvcf.data.video import VideoSpec, observation_frame
from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.rollout import EpisodeStepper, closed_loop_threads
from bvcf.tasks.disturbances import DisturbanceConfig
from bvcf.worker_process import WorkerError, WorkerProcess  # noqa: F401  WorkerError: what its workers raise

EPISODE_METRICS = ("completion_time", "path_deviation", "peak_contact_force")
"""the task's end-of-episode metrics an :class:`EpisodeResult` carries (``info`` keys, env 0)"""


@dataclass(frozen=True)
class EnvSpec:
    """How to make the evaluation env (picklable, so that a worker process makes its own)."""

    task: str
    camera_size: int
    disturbance: Union[str, DisturbanceConfig, None] = None
    """a preset name or a config (bvcf.tasks.disturbances), or None for the task's own level"""
    scene_camera: bool = False
    sim_backend: str = "physx_cpu"

    def make(self, num_envs: int = 1, seed: int = 0) -> ManiSkillTorchRLEnv:
        return ManiSkillTorchRLEnv(self.task, num_envs=num_envs, camera_size=self.camera_size, seed=seed,
                                   disturbance=self.disturbance, scene_camera=self.scene_camera,
                                   sim_backend=self.sim_backend)


@dataclass(frozen=True)
class RecordingSpec:
    """Where and how each episode is recorded (:class:`bvcf.data.recording.EpisodeRecorder`)."""

    folder: Path
    meta: dict
    """``method`` and ``task`` (and anything else the recording's meta should hold)"""
    level: str
    """the disturbance level the recording is named by"""
    image_stride: int = 10

    def path(self, seed: int) -> Path:
        """Where the episode of ``seed`` is saved (``recording_name``'s name under ``folder``)."""
        return Path(self.folder) / recording_name(self.meta.get("method", "policy"), self.meta["task"], self.level,
                                                  seed)


@dataclass
class EpisodeResult:
    """What one seed's episode gave."""

    seed: int
    success: bool
    first_success: Optional[int]
    """steps to the first success, None without one"""
    steps: int
    metrics: dict
    """:data:`EPISODE_METRICS` the task reported at the end (those it has)"""
    positions: np.ndarray
    """(steps, 3) TCP position before each step's action, metres"""
    wall_s: float
    """seconds from the reset to the end (recording saved), the episode's own wall time"""
    policy_s: float
    """seconds in the policy's ``act`` for this episode"""
    record_s: float = 0.0
    """seconds recording it: the recorder, and the video where it is filmed"""
    recording: Optional[Path] = None
    video: Optional[Path] = None
    """its mp4, where it was filmed (:class:`bvcf.data.video.VideoSpec`)"""


DONE_KEYS = ("done", "terminated", "truncated")
"""the reset's flags, which a step's observation does not carry (rows of one batch must share their keys)"""


def _metrics(info: dict, row: int) -> dict:
    return {key: float(info[key].reshape(-1)[row]) for key in EPISODE_METRICS if key in info}


def _to_numpy(td: TensorDict) -> dict:
    return {key: value.cpu().numpy() for key, value in td.items(include_nested=True, leaves_only=True)}


def _from_numpy(arrays: dict) -> TensorDict:
    td = TensorDict({}, batch_size=[1])
    for key, value in arrays.items():
        td[key] = torch.from_numpy(value)
    return td


class _Episodes:
    """One env's episodes, one at a time (in this process or in a worker): the env, its
    :class:`EpisodeStepper`, the recording, and a policy built beside the env where there is one."""

    def __init__(self, spec: EnvSpec, recording: Optional[RecordingSpec], env_policy: Optional[Callable],
                 first_seed: int, video: Optional[VideoSpec] = None):
        self.env = spec.make(seed=first_seed)
        self.recording = recording
        self.video, self.film = video, None
        self.env_policy = env_policy(self.env) if env_policy is not None else None
        if self.env_policy is not None:
            self.env_policy.eval()

    def begin(self, seed: int) -> TensorDict:
        self.seed, self.started, self.policy_s, self.positions = seed, time.perf_counter(), 0.0, []
        self.recorder = None if self.recording is None else EpisodeRecorder(
            self.env, dict(self.recording.meta, disturbance=self.recording.level, seed=seed),
            image_stride=self.recording.image_stride)
        self.stepper = EpisodeStepper(self.env, self.recorder, self.positions)
        obs = self.stepper.begin(seed)
        self.film, self.film_s = (None if self.video is None else self.video.writer(self.env, seed)), 0.0
        if self.env_policy is not None:
            self.env_policy.reset()
        return obs

    def step(self, out: Optional[TensorDict], policy_s: float = 0.0) -> bool:
        """Step with ``out`` (the policy's output for the last observation), or with the env-side policy's
        own action when ``out`` is None."""
        if self.film is not None:
            start = time.perf_counter()
            self.film.append(observation_frame(self.stepper.obs))
            self.film_s += time.perf_counter() - start
        if out is None:
            start = time.perf_counter()
            with torch.no_grad():
                out = self.env_policy.act(self.stepper.obs)
            policy_s = time.perf_counter() - start
        self.policy_s += policy_s
        with torch.no_grad():
            return self.stepper.step(out)

    def result(self) -> EpisodeResult:
        info = self.env.maniskill_env.unwrapped.get_info()
        path = None
        if self.recorder is not None:
            path = self.recording.path(self.seed)
            self.recorder.finish(info).save(path)
        video = None
        if self.film is not None:
            start = time.perf_counter()
            video, self.film = self.film.close(), None
            self.film_s += time.perf_counter() - start
        s = self.stepper
        return EpisodeResult(self.seed, s.first_success is not None, s.first_success, s.steps, _metrics(info, 0),
                             np.asarray(self.positions, np.float32).reshape(-1, 3),
                             time.perf_counter() - self.started, self.policy_s, s.record_s + self.film_s, path,
                             video)

    def begin_remote(self, seed: int) -> dict:
        """:meth:`begin` across a process boundary: the observation as numpy arrays."""
        return _to_numpy(self.begin(seed).exclude(*DONE_KEYS))

    def step_remote(self, args: tuple):
        """:meth:`step` across a process boundary, ``args`` = (the policy's output as numpy arrays or None,
        its share of the act time): the episode's result when it ended, else the next observation."""
        out, policy_s = args
        done = self.step(None if out is None else _from_numpy(out), policy_s)
        return self.result() if done else _to_numpy(self.stepper.obs)

    def close(self) -> None:
        if self.film is not None:
            self.film.discard()  # an episode that did not end: no video
        self.env.close()




def run_episodes(spec: EnvSpec, seeds: Iterable[int], policy=None, env_policy: Optional[Callable] = None,
                 num_envs: int = 1, recording: Optional[RecordingSpec] = None,
                 device: str = "cpu", video: Optional[VideoSpec] = None) -> Iterator[EpisodeResult]:
    """Run ``policy`` (or, with ``env_policy``, a policy built beside each env) from each seed; yield each
    episode's :class:`EpisodeResult` as it ends. Exactly one of ``policy`` and ``env_policy`` is given.
    ``video``: the seeds whose episodes are filmed, and where the videos go."""
    if (policy is None) == (env_policy is None):
        raise ValueError("give exactly one of policy and env_policy")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    seeds = list(seeds)
    if not seeds:
        return
    if spec.sim_backend != "physx_cpu":
        yield from _run_waves(spec, seeds, policy, env_policy, num_envs, recording, device, video)
    elif num_envs == 1:
        yield from _run_in_process(spec, seeds, policy, env_policy, recording, device, video)
    else:
        yield from _run_workers(spec, seeds, policy, env_policy, min(num_envs, len(seeds)), recording, device,
                                video)


def _act(policy, obs: TensorDict, device: str) -> tuple[TensorDict, float]:
    start = time.perf_counter()
    out = policy.act(obs.to(device)).to("cpu")
    return out, time.perf_counter() - start


def _run_in_process(spec, seeds, policy, env_policy, recording, device, video=None) -> Iterator[EpisodeResult]:
    episodes = _Episodes(spec, recording, env_policy, seeds[0], video)
    try:
        with torch.no_grad(), closed_loop_threads(device):
            for seed in seeds:
                obs = episodes.begin(seed)
                if policy is not None:
                    policy.reset()
                done = False
                while not done:
                    out, policy_s = (None, 0.0) if policy is None else _act(policy, obs, device)
                    done = episodes.step(out, policy_s)
                    obs = episodes.stepper.obs
                yield episodes.result()
    finally:
        episodes.close()


def _run_workers(spec, seeds, policy, env_policy, n, recording, device, video=None) -> Iterator[EpisodeResult]:
    context = multiprocessing.get_context("spawn")
    workers = [WorkerProcess(context, f"episode worker {k}", _Episodes, spec, recording, env_policy, seeds[k], video)
               for k in range(n)]
    # each row acts through its own copy of the policy on a batch of one: a learned policy's batched forward
    # parts from its batch-1 forward in the last bits, which a closed loop that touches a rim amplifies into
    # another episode; one copy per row keeps each seed's episode the single-env path's, bit for bit
    replicas = None if policy is None else [copy.deepcopy(policy) for _ in range(n)]
    try:
        for worker in workers:
            worker.receive()
        pending = iter(seeds)
        obs: dict[int, TensorDict] = {}

        def start(row: int) -> bool:
            seed = next(pending, None)
            if seed is None:
                return False
            workers[row].send("begin_remote", seed)
            obs[row] = _from_numpy(workers[row].receive())
            if replicas is not None:
                replicas[row].reset()
            return True

        active = [row for row in range(n) if start(row)]
        with torch.no_grad(), closed_loop_threads(device):
            while active:
                for row in active:  # a row's worker steps while the next row's action is computed
                    out, policy_s = (None, 0.0) if replicas is None else _act(replicas[row], obs[row], device)
                    workers[row].send("step_remote", (None if out is None else _to_numpy(out), policy_s))
                for row in list(active):
                    reply = workers[row].receive()
                    if isinstance(reply, EpisodeResult):
                        yield reply
                        if not start(row):
                            active.remove(row)
                    else:
                        obs[row] = _from_numpy(reply)
    finally:
        for worker in workers:
            worker.close()


def _run_waves(spec, seeds, policy, env_policy, n, recording, device, video=None) -> Iterator[EpisodeResult]:
    """GPU-batched: waves of ``n`` seeds in one env of ``n`` sub-scenes (the last wave pads with repeats of
    its seeds, whose results are dropped)."""
    env = spec.make(num_envs=n, seed=seeds[0])
    acting = policy if policy is not None else env_policy(env)
    acting.eval()
    max_steps = env.maniskill_env._max_episode_steps
    try:
        for first in range(0, len(seeds), n):
            wave = seeds[first:first + n]
            wave_seeds = wave + [wave[-1]] * (n - len(wave))
            started = time.perf_counter()
            td = env.reset_with_seeds(wave_seeds)
            acting.reset()
            recorders = [None] * len(wave)
            if recording is not None:
                recorders = [EpisodeRecorder(env, dict(recording.meta, disturbance=recording.level, seed=seed),
                                             env_index=i, image_stride=recording.image_stride)
                             for i, seed in enumerate(wave)]
                for recorder in recorders:
                    recorder.start()
            rows = range(len(wave))
            films = [None if video is None else video.writer(env, seed) for seed in wave]
            positions = [[] for _ in rows]
            steps, first_success, policy_s, record_s = [0] * len(wave), [None] * len(wave), [0.0] * len(wave), \
                [0.0] * len(wave)
            ended: dict[int, EpisodeResult] = {}
            with torch.no_grad():
                for t in range(max_steps):
                    live = [i for i in rows if i not in ended]
                    tcp = td["tcp_pose"][:, :3].cpu().numpy()
                    for i in live:
                        positions[i].append(tcp[i].copy())
                        if films[i] is not None:
                            begin = time.perf_counter()
                            films[i].append(observation_frame(td, i))
                            record_s[i] += time.perf_counter() - begin
                    start = time.perf_counter()
                    out = acting.act(td.to(device)).to(env.device)
                    for i in live:
                        policy_s[i] += (time.perf_counter() - start) / len(live)
                    td["action"] = out["action"]
                    result = env.step(td)["next"]
                    success = result["success"].reshape(-1).cpu()
                    done = result["done"].reshape(-1).cpu() | (t + 1 >= max_steps)
                    for i in live:
                        steps[i] += 1
                        if recorders[i] is not None:
                            begin = time.perf_counter()
                            recorders[i].record(td, out, out["action"], result["success"])
                            record_s[i] += time.perf_counter() - begin
                        if first_success[i] is None and bool(success[i]):
                            first_success[i] = t + 1
                    finished = [i for i in live if bool(done[i])]
                    if finished:
                        info = env.maniskill_env.unwrapped.get_info()
                        for i in finished:
                            path = None
                            if recorders[i] is not None:
                                path = recording.path(wave[i])
                                recorders[i].finish(info).save(path)
                            filmed = films[i].close() if films[i] is not None else None
                            ended[i] = EpisodeResult(wave[i], first_success[i] is not None, first_success[i],
                                                     steps[i], _metrics(info, i),
                                                     np.asarray(positions[i], np.float32).reshape(-1, 3),
                                                     time.perf_counter() - started, policy_s[i], record_s[i], path,
                                                     filmed)
                    td = result.exclude("done", "terminated", "truncated", "reward")
                    if len(ended) == len(wave):
                        break
            yield from (ended[i] for i in rows)
    finally:
        env.close()

