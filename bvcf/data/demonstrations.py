"""Expert demonstrations in ManiSkill's trajectory format.

    python -m bvcf.collect --task UR5ePegInsertion-v1 --episodes 100 --obs-mode rgbd

writes ``demos/UR5ePegInsertion-v1/trajectory.rgbd.pd_ee_delta_pose.physx_cpu.h5``
and its ``.json`` (env_info, episodes with reset_kwargs and success; the h5
holds actions, env_states, obs and rewards per ``traj_<id>``), which
ManiSkill's own tools read; ``python -m bvcf.replay`` replays it.

Episode ``k`` is seeded with ``seed_start + k``. Each episode is written to
disk as soon as it ends, into ``*.partNNN.h5`` files next to a manifest of
the seeds tried; a run that is interrupted picks up after the last seed on
disk, and the parts are merged into the one file when the count is reached.
By default only successful episodes are kept. Each episode also holds
``expert_actions``, the expert's clean command per step: with
``--action-noise`` the executed ``actions`` are perturbed (DART-style) and
training uses the clean label.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import h5py
import torch
from tqdm import tqdm

import bvcf  # noqa: F401  registers the tasks
from bvcf.cli import run_command
from bvcf.data.dataset import LABEL_DATASET
from bvcf.envs import POLICY_CAMERA_SIZE
from bvcf.files import atomic_write_json
from bvcf.tasks import TASK_IDS, make_task, setting_options
from bvcf.tasks.disturbances import PRESETS
from bvcf.tasks.experts import EXPERTS, expert_revision, run_expert_episode
from bvcf.worker_process import WorkerProcess

CONTROL_MODE = "pd_ee_delta_pose"
MANIFEST = "collect_manifest.json"


@dataclass
class CollectConfig:
    task: str = "UR5ePegInsertion-v1"
    """one of our task ids"""
    episodes: int = 100
    """episodes to keep (successful ones unless --keep-failures)"""
    obs_mode: Literal["state", "state_dict", "rgbd", "rgb", "depth", "pointcloud"] = "state"
    out: Optional[Path] = None
    """output folder; default demos/<task>"""
    disturbance: Optional[str] = None
    """disturbance preset (none, moderate, strong); default: the task's own"""
    camera_size: int = POLICY_CAMERA_SIZE
    """width and height of both cameras (default: the size the policies train at, bvcf.envs)"""
    seed_start: int = 0
    keep_failures: bool = False
    """keep failed episodes too"""
    action_noise: float = 0.0
    """std of noise on the expert's translation command (normalised units), so demonstrations
    include the expert recovering from off-path states"""
    yaw_noise: float = 0.0
    """std of noise on the expert's rotation command about the vertical (normalised units), at every step, held
    or not, so demonstrations include the expert turning a held body the last of the way near the target"""
    overwrite: bool = False
    """replace an existing, different collection in the output folder"""
    max_attempts: Optional[int] = None
    """give up after this many episodes tried; default 2 * episodes + 10"""
    hold_steps: int = 0
    """steps recorded after the expert's first success (it holds still): more of the final state, which behaviour
    cloning otherwise sees for only the task's few success steps"""
    objects: Optional[tuple[str, ...]] = None
    """tabletop-object tasks: draw the object from these only (a narrowed setting; default: all)"""
    pose_scale: float = 1.0
    """tabletop-object tasks: scale of the object's placement ranges (0: the centre, yaw 0)"""
    num_envs: int = 1
    """episodes collected side by side, one CPU worker process each (each writes its own part file); the
    collection is the one a single env gives: the same seeds tried, the same episodes kept"""


@dataclass
class CollectResult:
    trajectory_path: Path
    kept: int
    attempted: int


def _settings(config: CollectConfig) -> dict:
    """What must match for a folder's episodes to belong to one collection (as the manifest's JSON holds it)."""
    return dict(task=config.task, obs_mode=config.obs_mode, control_mode=CONTROL_MODE,
                disturbance=config.disturbance, camera_size=config.camera_size,
                seed_start=config.seed_start, keep_failures=config.keep_failures, action_noise=config.action_noise,
                **({"hold_steps": config.hold_steps} if config.hold_steps else {}),
                **({"yaw_noise": config.yaw_noise} if config.yaw_noise else {}),
                **({"expert_revision": expert_revision(config.task)} if expert_revision(config.task) > 1 else {}),
                **{k: list(v) if isinstance(v, tuple) else v for k, v in task_options(config).items()})


def task_options(config) -> dict:
    """The narrowed setting a config names (``objects``, ``pose_scale``), as ``gym.make`` kwargs."""
    return setting_options(config.task, config.objects, config.pose_scale)


def trajectory_stem(config: CollectConfig) -> str:
    return f"trajectory.{config.obs_mode}.{CONTROL_MODE}.physx_cpu"


def _valid_episodes(h5_path: Path) -> list[dict]:
    """The episodes of one file that are listed in its json and complete in its h5."""
    json_path = h5_path.with_suffix(".json")
    try:
        listed = json.loads(json_path.read_text())["episodes"]
        with h5py.File(h5_path, "r") as h5:
            return [ep for ep in listed if f"traj_{ep['episode_id']}" in h5
                    and len(h5[f"traj_{ep['episode_id']}"]["actions"]) == ep["elapsed_steps"]]
    except (OSError, KeyError, ValueError):
        return []


def _repair(h5_path: Path, episodes: list[dict]) -> None:
    """Drop from a file's json the episodes its h5 lost (an interrupted write)."""
    json_path = h5_path.with_suffix(".json")
    data = json.loads(json_path.read_text())
    if len(data["episodes"]) != len(episodes):
        data["episodes"] = episodes
        atomic_write_json(json_path, data)


class Collection:
    """The state of one output folder: its manifest and its trajectory files."""

    def __init__(self, config: CollectConfig):
        self.config = config
        self.folder = Path(config.out or Path("demos") / config.task)
        self.stem = trajectory_stem(config)
        self.manifest_path = self.folder / MANIFEST

    def files(self) -> list[Path]:
        pattern = re.compile(re.escape(self.stem) + r"(\.part\d{3})?\.h5$")
        return sorted(p for p in self.folder.glob("trajectory.*.h5") if pattern.match(p.name))

    def prepare(self) -> dict[int, bool]:
        """Check the folder, clear it on --overwrite, and return {seed: kept} of the episodes done."""
        foreign = [p for p in self.folder.glob("trajectory.*") if not p.name.startswith(self.stem + ".")]
        manifest = json.loads(self.manifest_path.read_text()) if self.manifest_path.exists() else None
        incompatible = bool(foreign) or (manifest is not None and manifest["settings"] != _settings(self.config)) \
            or (manifest is None and bool(self.files()))
        if incompatible and not self.config.overwrite:
            found = manifest["settings"] if manifest else [p.name for p in foreign or self.files()]
            raise FileExistsError(f"{self.folder} holds a different collection ({found}); "
                                  f"pick another --out or pass --overwrite to replace it")
        if incompatible or (self.config.overwrite and self.folder.exists()):
            for path in list(self.folder.glob("trajectory.*")) + [self.manifest_path]:
                path.unlink(missing_ok=True)
            manifest = None
        self.folder.mkdir(parents=True, exist_ok=True)
        done: dict[int, bool] = {int(k): v for k, v in (manifest or {}).get("attempts", {}).items()}
        self.drop_merged_parts()
        on_disk = set()
        for path in self.files():
            episodes = _valid_episodes(path)
            if not episodes and path.exists():
                path.unlink()
                path.with_suffix(".json").unlink(missing_ok=True)
                continue
            _repair(path, episodes)
            on_disk |= {int(ep["reset_kwargs"]["seed"]) for ep in episodes}
        # a kept episode whose file was lost is tried again; one on disk but not yet in the manifest counts
        done = {seed: kept for seed, kept in done.items() if not kept or seed in on_disk}
        done.update({seed: True for seed in on_disk})
        return done

    def next_part(self) -> Path:
        numbers = [int(m.group(1)) for p in self.files() if (m := re.search(r"\.part(\d{3})\.h5$", p.name))]
        return self.folder / f"{self.stem}.part{max(numbers, default=-1) + 1:03d}"

    def save_manifest(self, done: dict[int, bool]) -> None:
        atomic_write_json(self.manifest_path, dict(settings=_settings(self.config),
                                             attempts={str(k): v for k, v in sorted(done.items())}))

    def final(self) -> Path:
        return self.folder / f"{self.stem}.h5"

    def drop_merged_parts(self) -> None:
        """Remove the part files whose episodes the merged file already holds (a merge that died after
        renaming the merged file into place, before removing every part)."""
        final = self.final()
        if not final.is_file():
            return
        merged = {int(ep["reset_kwargs"]["seed"]) for ep in _valid_episodes(final)}
        for path in self.files():
            if path == final:
                continue
            seeds = {int(ep["reset_kwargs"]["seed"]) for ep in _valid_episodes(path)}
            if seeds <= merged:
                path.unlink()
                path.with_suffix(".json").unlink(missing_ok=True)

    def merge(self) -> Path:
        """Merge every file into ``<stem>.h5`` (atomically) and remove the parts, once the merged file is in
        place. Idempotent: parts the merged file already holds are dropped, not merged again."""
        from mani_skill.trajectory.merge_trajectory import merge_trajectories

        self.drop_merged_parts()
        final = self.final()
        files = self.files()
        if files == [final]:
            return final
        tmp = self.folder / f"{self.stem}.merging.h5"
        merge_trajectories(str(tmp), [str(p) for p in files])
        data = json.loads(tmp.with_suffix(".json").read_text())
        # seed order, whichever part (or worker) an episode came from
        data["episodes"].sort(key=lambda ep: (int(ep["reset_kwargs"]["seed"]), ep["episode_id"]))
        atomic_write_json(tmp.with_suffix(".json"), data)
        os.replace(tmp, final)
        os.replace(tmp.with_suffix(".json"), final.with_suffix(".json"))
        for path in files:
            if path != final:
                path.unlink()
                path.with_suffix(".json").unlink(missing_ok=True)
        return final


def store_labels(recorder, labels: list) -> None:
    """Write the labeller's commands of the episode ``recorder`` (ManiSkill's RecordEpisode) just flushed,
    (T, A), as ``expert_actions`` beside its executed ``actions``."""
    recorder._h5_file[f"traj_{recorder._episode_id}"].create_dataset(
        LABEL_DATASET, data=torch.cat(labels).cpu().numpy().astype("float32"))


def check_config(config: CollectConfig) -> None:
    """Every field in its valid range (ValueError naming it), before anything runs."""
    if config.task not in TASK_IDS:
        raise ValueError(f"--task: unknown task id {config.task!r}; our tasks: {', '.join(TASK_IDS)}")
    if config.task not in EXPERTS:
        raise ValueError(f"--task {config.task} has no scripted expert; experts: {', '.join(EXPERTS)}")
    if config.disturbance is not None and config.disturbance not in PRESETS:
        raise ValueError(f"--disturbance: unknown level {config.disturbance!r}; valid: {', '.join(PRESETS)}")
    if config.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {config.episodes}")
    if config.max_attempts is not None and config.max_attempts < 1:
        raise ValueError(f"--max-attempts must be >= 1, got {config.max_attempts}")
    if not 0 <= config.action_noise <= 1:
        raise ValueError(f"--action-noise must be in [0, 1], got {config.action_noise}")
    if not 0 <= config.yaw_noise <= 1:
        raise ValueError(f"--yaw-noise must be in [0, 1], got {config.yaw_noise}")
    if config.camera_size < 8:
        raise ValueError(f"--camera-size must be >= 8, got {config.camera_size}")
    if config.seed_start < 0:
        raise ValueError(f"--seed-start must be >= 0, got {config.seed_start}")
    if config.hold_steps < 0:
        raise ValueError(f"--hold-steps must be >= 0, got {config.hold_steps}")
    if config.num_envs < 1:
        raise ValueError(f"--num-envs must be >= 1, got {config.num_envs}")
    task_options(config)


class _Recorder:
    """One env with ManiSkill's RecordEpisode writing to one part file, and the task's expert: runs a seeded
    episode, then keeps or drops it."""

    def __init__(self, config: CollectConfig, folder: Path, part: Path):
        from mani_skill.utils.wrappers.record import RecordEpisode

        kwargs = dict(obs_mode=config.obs_mode, control_mode=CONTROL_MODE, render_mode="rgb_array",
                      camera_width=config.camera_size, camera_height=config.camera_size, **task_options(config))
        if config.disturbance is not None:
            kwargs["disturbance"] = config.disturbance
        self.config = config
        self.env = RecordEpisode(make_task(config.task, **kwargs), str(folder), trajectory_name=part.name,
                                 save_video=False, save_on_reset=False, source_type="motion_planning",
                                 source_desc=f"bvcf scripted expert {EXPERTS[config.task].__name__}")
        self.expert = EXPERTS[config.task](self.env)

    def run(self, seed: int) -> bool:
        """Run the episode of ``seed``; whether it succeeded."""
        self.labels: list = []
        info = run_expert_episode(self.env, self.expert, seed, self.env.max_episode_steps, self.config.action_noise,
                                  self.labels, self.config.hold_steps, yaw_noise=self.config.yaw_noise)
        return bool(info["success"][0])

    def finish(self, keep: bool) -> None:
        self.env.flush_trajectory(save=keep)
        if keep:  # the expert's clean commands beside the executed (perturbed) ones
            store_labels(self.env, self.labels)
        self.env._h5_file.flush()

    def close(self) -> None:
        self.env.close()


def collect(config: CollectConfig) -> CollectResult:
    check_config(config)
    collection = Collection(config)
    done = collection.prepare()
    kept = sum(done.values())
    attempts_left = (config.max_attempts or 2 * config.episodes + 10) - len(done)
    if kept >= config.episodes:
        return CollectResult(collection.merge(), kept, len(done))
    progress = tqdm(total=config.episodes, initial=kept, desc=f"{config.task} demos", unit="ep")
    run = _collect_in_workers if config.num_envs > 1 else _collect_here
    try:
        kept = run(config, collection, done, kept, attempts_left, progress)
    finally:
        progress.close()
    if kept < config.episodes:
        raise ValueError(f"only {kept} of {config.episodes} episodes succeeded in {len(done)} tries; "
                         f"run again to go on or raise --max-attempts")
    return CollectResult(collection.merge(), kept, len(done))


def _note(config, collection, done, seed, keep, progress) -> None:
    done[seed] = keep
    collection.save_manifest(done)
    progress.update(int(keep))
    progress.set_postfix(seed=seed, success_rate=f"{sum(done.values())}/{len(done)}")


def _collect_here(config, collection, done, kept, attempts_left, progress) -> int:
    recorder = _Recorder(config, collection.folder, collection.next_part())
    seed = config.seed_start
    try:
        while kept < config.episodes and attempts_left > 0:
            while seed in done:
                seed += 1
            keep = recorder.run(seed) or config.keep_failures
            recorder.finish(keep)
            _note(config, collection, done, seed, keep, progress)
            kept += keep
            attempts_left -= 1
    finally:
        recorder.close()
    return kept


def _collect_in_workers(config, collection, done, kept, attempts_left, progress) -> int:
    """The seeds go out in order to ``num_envs`` workers; the outcomes are settled in seed order, so an episode
    is kept exactly when the single-env collection keeps it, and a seed past the single-env run's last is
    dropped and left out of the manifest (a later, larger collection tries it afresh)."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    base = collection.next_part()
    number = int(base.name.rsplit(".part", 1)[1])
    workers = [WorkerProcess(context, f"collection worker {k}", _Recorder, config, collection.folder,
                             base.with_name(f"{collection.stem}.part{number + k:03d}"))
               for k in range(config.num_envs)]

    def seeds():
        seed = config.seed_start
        while True:
            while seed in done:
                seed += 1
            yield seed
            seed += 1

    upcoming = seeds()
    running: dict[int, int] = {}  # worker -> seed
    outcomes: dict[int, tuple[int, bool]] = {}  # seed -> (worker, success), waiting to be settled in order
    handed = 0
    try:
        for worker in workers:
            worker.receive()  # built
        while True:
            waiting = {worker for worker, _ in outcomes.values()}  # holds an episode not yet kept or dropped
            for k in range(config.num_envs):
                if k not in running and k not in waiting and handed < attempts_left and kept < config.episodes:
                    running[k] = next(upcoming)
                    handed += 1
                    workers[k].send("run", running[k])
            if not running and not outcomes:
                return kept
            for k in list(running):
                outcomes[running.pop(k)] = (k, workers[k].receive())
                # settle every outcome whose lower seeds are all settled
                while outcomes and min(outcomes) == min(set(outcomes) | set(running.values())):
                    seed = min(outcomes)
                    worker, success = outcomes.pop(seed)
                    wanted = kept < config.episodes
                    keep = wanted and (success or config.keep_failures)
                    workers[worker].send("finish", keep)
                    workers[worker].receive()
                    if wanted:
                        _note(config, collection, done, seed, keep, progress)
                        kept += keep
    finally:
        for worker in workers:
            worker.close()


def main(config: CollectConfig) -> None:
    result = collect(config)
    print(f"{result.kept} episodes ({result.attempted} tried) in {result.trajectory_path}")


if __name__ == "__main__":
    run_command(main, CollectConfig)
