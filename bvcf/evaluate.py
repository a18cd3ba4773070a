"""Closed-loop evaluation: ``python -m bvcf.evaluate`` measures the paper's Tables 1-2 and Figures 2-5.

Episodes run through :func:`bvcf.batched_rollout.run_episodes` (one after another, or ``--num-envs`` side
by side: CPU worker processes, each acting through its own copy of the policy, or ``physx_cuda`` waves). The
harness runs methods x tasks x disturbance levels x trials. Every method sees the same seeds (``seed_start``
on, disjoint from every training seed: demonstrations use 0, 1, ..., RL training episodes start at
:data:`bvcf.baselines.rl_ppo.RL_SEED_BASE`), and the disturbances draw from
per-episode generators seeded by the seed, so two methods meet the same
lighting, noise and pushes. Trained methods are found by their checkpoint's
identity under ``--runs`` (or named with ``--checkpoint label=path``); a
method without one is reported with the command that trains it and the
others still run. Each finished trial is appended to
``<out>/trials/<method>__<task>__<level>.jsonl`` at once, so an interrupted
run loses no finished trial and a rerun skips them. At the end
``results.json`` (every run's command, versions, checkpoint hashes, and per
cell its trial file, trials, successes and evaluation wall time) and the
report (:mod:`bvcf.report`) are written.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
from tqdm import tqdm

from bvcf.batched_rollout import EnvSpec, EpisodeResult, RecordingSpec, run_episodes
from bvcf.checkpoint import (TRAINING_COST_KEYS, MissingCheckpointError, checkpoint_identity, discover_checkpoints, load_policy,
                             training_cost)
from bvcf.cli import run_command
from bvcf.data.recording import recording_name
from bvcf.data.video import VideoSpec
from bvcf.envs import POLICY_CAMERA_SIZE
from bvcf.files import append_jsonl, atomic_write_json, read_jsonl, temporary_path
from bvcf.registry import (EXPERT_LABEL, TABLE1_ROWS, ablation_flag, build_policy, is_trainable, method_config,
                           parse_label)
from bvcf.report import read_trials, write_report
from bvcf.rollout import PrivilegedExpertPolicy
from bvcf.tasks.disturbances import DEFAULT_LEVEL, PRESETS, level_disturbance
from bvcf.tasks.experts import expert_reference
from bvcf.tasks import TASK_IDS, task_class
from bvcf.tasks.base import time_aligned_error
from bvcf.seeds import PROTOCOL, TEST_SEEDS, predates_protocol

EVAL_SEED_START = TEST_SEEDS.start
"""the published tables' first trial seed: the test seeds (bvcf.seeds)"""

# the harness --------------------------------------------------------------------------------------------------

@dataclass
class EvaluateConfig:
    methods: tuple[str, ...] = TABLE1_ROWS
    """method labels: registry names, bvcf-<switch> for the ablations (bvcf.registry.ABLATIONS: Table 2 is
    --methods bvcf bvcf-no_uaaf bvcf-no_gat_tf bvcf-no_graph_attention bvcf-no_temporal_memory bvcf-no_e2e
    static_attention), bvcf-no_scaffold (BVCF without the task scaffold), and expert (the privileged scripted
    expert, a reference row)"""
    tasks: tuple[str, ...] = TASK_IDS
    levels: tuple[str, ...] = (DEFAULT_LEVEL,)
    """disturbance levels: default (each task's own), none, moderate, strong; none and strong give robustness"""
    trials: int = 100
    seed_start: int = EVAL_SEED_START
    runs: Path = Path("runs")
    """searched for checkpoint.pt files of trained methods"""
    checkpoint: tuple[str, ...] = ()
    """explicit checkpoints, label=path (for every task it was trained on)"""
    out: Path = Path("runs/evaluation")
    camera_size: Optional[int] = None
    """wrist image size; default: each checkpoint's own (the size it was trained at), else
    bvcf.envs.POLICY_CAMERA_SIZE"""
    image_stride: int = 10
    """every this many steps an image goes into the episode recordings"""
    record: bool = True
    video: int = 0
    """the first this many trials of each (method, task, level) cell are filmed as they run: an mp4 each under
    <out>/videos/, named as its recording, the wrist and the scene camera side by side, a frame per step
    (python -m bvcf.replay --mp4 makes one from any recording afterwards)"""
    quick: bool = False
    """a <= 10-minute preset: 5 trials of UR5eGrasp-v1 at its default level"""
    workers: int = 1
    """processes running (method, task, level) cells side by side"""
    num_envs: int = 1
    """episodes of one cell run side by side: on the CPU one worker process per env and one copy of the policy
    per env (each seed's episode exactly as with 1); on physx_cuda one env of this many sub-scenes, the policy
    acting on them as one batch"""
    sim_backend: str = "physx_cpu"
    """physx_cpu, or physx_cuda (needs a CUDA GPU) for GPU-batched episodes"""
    device: str = "cpu"
    """where the policies run (cuda with physx_cuda)"""
    overwrite: bool = False
    """discard the trials already in --out (needed when the settings or a checkpoint differ)"""
    replace: bool = False
    """discard only the trials (and recordings) of the named (method, task) cells whose checkpoint differs from
    the one --out recorded, or whose trials predate the current protocol (bvcf.seeds.PROTOCOL), keeping every
    other cell: a method trained again, or a cell of the old protocol, is evaluated afresh"""
    compile: bool = False
    """compile each policy's per-step inference where the method supports it (``Policy.compile_inference``,
    BVCF and its ablations; needs a C++ compiler); its closed-loop and policy Hz figures are then the compiled
    ones. The compiled graph rounds its floats otherwise than the eager one, so a seed's episode can part from
    the eager episode of that seed: an output folder holds one or the other"""


def resolved(config: EvaluateConfig) -> EvaluateConfig:
    """The config with every method, task and level checked (ValueError naming the bad one), and
    ``--quick`` applied: 5 trials at the default level, of UR5eGrasp-v1 unless tasks were named."""
    import dataclasses


    for label in config.methods:
        if label != EXPERT_LABEL:
            parse_label(label)
    for task in config.tasks:
        if task not in TASK_IDS:
            raise ValueError(f"--tasks: unknown task {task!r}; our tasks: {', '.join(TASK_IDS)}")
    for level in config.levels:
        if level not in (DEFAULT_LEVEL, *PRESETS):
            raise ValueError(f"--levels: unknown level {level!r}; valid: {DEFAULT_LEVEL}, {', '.join(PRESETS)}")
    if config.sim_backend not in ("physx_cpu", "physx_cuda"):
        raise ValueError(f"--sim-backend must be physx_cpu or physx_cuda, got {config.sim_backend!r}")
    if config.sim_backend == "physx_cuda" and not torch.cuda.is_available():
        raise ValueError("--sim-backend physx_cuda needs a CUDA GPU; none is visible to torch here")
    for name, low in (("trials", 1), ("camera_size", 8), ("image_stride", 1), ("workers", 1), ("num_envs", 1)):
        if getattr(config, name) is not None and getattr(config, name) < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(config, name)}")
    if config.seed_start < 0:
        raise ValueError(f"--seed-start must be >= 0, got {config.seed_start}")
    if config.video < 0:
        raise ValueError(f"--video must be >= 0, got {config.video}")
    if not Path(config.runs).is_dir() and not config.checkpoint:
        trained = [label for label in config.methods if label != EXPERT_LABEL and is_trainable(parse_label(label)[0])]
        if trained:
            raise ValueError(f"--runs {config.runs}: no such folder (it is searched for the checkpoints of "
                             f"{', '.join(trained)}; python -m bvcf.train writes them under runs/)")
    if config.quick:
        tasks = ("UR5eGrasp-v1",) if tuple(config.tasks) == TASK_IDS else config.tasks
        return dataclasses.replace(config, tasks=tasks, levels=(DEFAULT_LEVEL,), trials=min(config.trials, 5))
    return config


SETTINGS_FILE = "settings.json"
SHARED_SETTINGS = ("seed_start", "trials", "camera_size", "image_stride", "record", "compile", "sim_backend")
"""what every trial in one output folder must share: a compiled policy's floats, and the GPU simulation, make
other episodes of the same seeds"""
SETTINGS_BEFORE_RECORDED = dict(compile=False, sim_backend="physx_cpu")
"""the value of a shared setting in a folder whose settings.json was written before it was recorded"""


def check_settings(config: EvaluateConfig, checkpoint_hashes: dict[str, str]) -> None:
    """Record the folder's settings on its first run; on later runs refuse other settings (or another
    checkpoint for a method and task already evaluated there) unless ``--overwrite``, which starts afresh, or,
    for another checkpoint alone, ``--replace``, which discards that cell's trials and recordings."""
    import shutil

    out = Path(config.out)
    path = out / SETTINGS_FILE
    current = {name: getattr(config, name) for name in SHARED_SETTINGS}
    saved = None
    if path.is_file():
        try:
            saved = json.loads(path.read_text())
        except json.JSONDecodeError:
            saved = None
    has_trials = any((out / "trials").glob("*.jsonl"))
    if config.overwrite:
        for name in ("trials", "recordings"):
            shutil.rmtree(out / name, ignore_errors=True)
        saved, has_trials = None, False
    if has_trials and not isinstance(saved, dict):
        raise ValueError(f"{out} holds trials of an evaluation whose settings are not recorded; "
                         f"pass --overwrite to start afresh, or another --out")
    if isinstance(saved, dict):
        folder = {k: saved.get(k, SETTINGS_BEFORE_RECORDED.get(k)) for k in SHARED_SETTINGS}
        differ = [f"{k}: folder {folder[k]!r} vs now {current[k]!r}" for k in SHARED_SETTINGS
                  if folder[k] != current[k]]
        retrained = [cell for cell, digest in checkpoint_hashes.items()
                     if saved.get("checkpoints", {}).get(cell, digest) != digest]
        retrain_hint = ", --replace to evaluate the retrained cells afresh" if retrained else ""
        if config.replace and not differ:
            old_protocol = [f"{label}/{task}" for label in config.methods for task in config.tasks
                            if _predates_protocol(out, label, task)]
            for cell in set(retrained) | set(old_protocol):
                _discard_cell(out, *cell.split("/", 1))
        else:
            differ += [f"checkpoint of {cell}: folder sha256 {saved['checkpoints'][cell][:12]} vs now "
                       f"{checkpoint_hashes[cell][:12]}" for cell in retrained]
        if differ:
            raise ValueError(f"{out} holds an evaluation made with other settings ({'; '.join(differ)}); "
                             f"pass --overwrite to replace it{retrain_hint}, or another --out")
    merged = dict((saved or {}).get("checkpoints", {}), **checkpoint_hashes)
    atomic_write_json(path, dict(current, checkpoints=merged))


def run_folder(runs: Path, label: str, task: str) -> Path:
    """The training run folder the commands suggest for ``label`` on ``task`` under ``runs``."""
    return Path(runs) / f"{label}-{task}"


def train_command(label: str, task: str, runs: Path = Path("runs")) -> str:
    """The ``bvcf.train`` command that trains ``label`` (ablation flags included) on ``task``."""
    method, switches = parse_label(label)
    flags = "".join(f" {ablation_flag(s)}" for s in switches)
    return f"python -m bvcf.train --method {method}{flags} --task {task} --run-dir {run_folder(runs, label, task)}"


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _cell_file(out: Path, label: str, task: str, level: str) -> Path:
    return out / "trials" / f"{label}__{task}__{level}.jsonl"


def _predates_protocol(out: Path, label: str, task: str) -> bool:
    """Whether any trial of ``label`` on ``task`` in ``out`` was run under another protocol than
    :data:`bvcf.seeds.PROTOCOL` (trials from before it was recorded carry none): the report's old-protocol mark."""
    trials = _cell_file(out, label, task, "*")
    return any(predates_protocol(read_jsonl(path)) for path in trials.parent.glob(trials.name))


def _discard_cell(out: Path, label: str, task: str) -> None:
    """Delete every level's trials and recordings of ``label`` on ``task`` (labels and tasks are checked names,
    so the wildcards below match nothing else)."""
    trials = _cell_file(out, label, task, "*")
    for stale in (*trials.parent.glob(trials.name), *(out / "recordings").glob(recording_name(label, task, "*", "*"))):
        stale.unlink()


def make_policy(label: str, task: str, checkpoints: dict, device: str = "cpu"):
    """The policy evaluated as ``label`` on ``task``; raises MissingCheckpointError naming how to train it."""

    method, _ = parse_label(label)
    if not is_trainable(method):
        return build_policy(method, method_config(method, task=task)), None
    path = checkpoints.get((label, task))
    if path is None:
        raise MissingCheckpointError(f"no checkpoint of {label} on {task} under the runs folder; train it with: "
                          f"{train_command(label, task)}")
    policy, _ = load_policy(path, device)
    return policy, path


def camera_size_of(config: EvaluateConfig, checkpoint: Optional[Path]) -> int:
    """The wrist image size a cell runs at: ``--camera-size`` if given, else the checkpoint's own (the size it
    was trained at), else :data:`bvcf.envs.POLICY_CAMERA_SIZE`."""
    if config.camera_size is not None:
        return config.camera_size
    if checkpoint is not None:
        return int(checkpoint_identity(checkpoint).get("camera_size", POLICY_CAMERA_SIZE))
    return POLICY_CAMERA_SIZE


def reference(out: Path, task: str, level: str, seed: int):
    """The privileged expert's TCP trajectory on (task, level, seed), computed once per evaluation folder and
    shared by every method (``references/*.npy``)."""
    import numpy as np


    path = out / "references" / f"{task}__{level}__seed{seed}.npy"
    if path.is_file():
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError):
            pass  # a torn file of a killed run: computed again
    positions = expert_reference(task, seed, level_disturbance(level))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    with open(tmp, "wb") as f:
        np.save(f, positions, allow_pickle=False)
    os.replace(tmp, path)
    return positions


def run_cell(config: EvaluateConfig, label: str, task: str, level: str, checkpoints: dict,
             progress: Optional[tqdm] = None) -> dict:
    """The trials of one (method, task, level) not yet on disk; returns what happened to the cell."""

    out = Path(config.out)
    cell_file = _cell_file(out, label, task, level)
    done = {t["seed"] for t in read_jsonl(cell_file)}
    seeds = [config.seed_start + k for k in range(config.trials)]
    todo = [s for s in seeds if s not in done]
    if progress is not None:
        progress.update(len(seeds) - len(todo))
    if not todo:
        return dict(label=label, task=task, level=level, ran=0)
    try:
        policy, checkpoint = (None, None) if label == EXPERT_LABEL else \
            make_policy(label, task, checkpoints, config.device)
    except (MissingCheckpointError, ImportError) as error:
        if progress is not None:
            progress.update(len(todo))
        return dict(label=label, task=task, level=level, ran=0, missing=str(error))
    if config.compile and policy is not None:
        policy.compile_inference()
    disturbance = level_disturbance(level)
    level_name = disturbance or task_class(task).default_disturbance
    filmed = tuple(seed for seed in todo if seed - config.seed_start < config.video)
    video = VideoSpec(out / "videos", label, task, level_name, filmed) if filmed else None
    # only recordings and videos need the scene camera (it leaves the episodes as they are)
    spec = EnvSpec(task, camera_size_of(config, checkpoint), disturbance,
                   scene_camera=config.record or video is not None, sim_backend=config.sim_backend)
    recording = None if not config.record else RecordingSpec(
        out / "recordings", dict(method=label, task=task, checkpoint=str(checkpoint) if checkpoint else None),
        level_name, config.image_stride)
    if policy is not None:
        policy.eval()
    cell_file.parent.mkdir(parents=True, exist_ok=True)
    for episode in run_episodes(spec, todo, policy, PrivilegedExpertPolicy if label == EXPERT_LABEL else None,
                                config.num_envs, recording, config.device, video):
        append_jsonl(cell_file, trial_record(config, label, task, level, level_name, episode))  # on disk at once
        if progress is not None:
            progress.update(1)
            progress.set_postfix(method=label, task=task, success=episode.success)
    return dict(label=label, task=task, level=level, ran=len(todo))


def trial_record(config: EvaluateConfig, label: str, task: str, level: str, level_name: str,
                 episode: EpisodeResult) -> dict:
    """One line of a cell's trial file: the episode's outcome, metrics and timings."""
    metric = lambda key: episode.metrics.get(key, math.nan)  # noqa: E731
    record = dict(protocol=PROTOCOL, method=label, task=task, level=level, disturbance=level_name,
                  seed=episode.seed, trial=episode.seed - config.seed_start, success=episode.success,
                  steps=episode.steps, completion_time=metric("completion_time"),
                  trajectory_error=time_aligned_error(list(episode.positions),
                                                      reference(Path(config.out), task, level, episode.seed)),
                  path_deviation=metric("path_deviation"), peak_contact_force=metric("peak_contact_force"),
                  wall_s=episode.wall_s, steps_per_s=episode.steps / max(episode.wall_s - episode.record_s, 1e-9),
                  policy_hz=episode.steps / max(episode.policy_s, 1e-9))
    if episode.recording is not None:
        record["recording"] = str(episode.recording.relative_to(config.out))
    return record


def _run_cell_job(args):
    config, label, task, level, checkpoints = args
    torch.set_num_threads(1)
    return run_cell(config, label, task, level, checkpoints)


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    found = {}
    for name in ("bvcf", "torch", "torchrl", "mani-skill", "sapien", "numpy", "scipy"):
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = None
    return found


def cell_summaries(trials: list[dict]) -> list[dict]:
    """One line per (method, task, level) cell: its trial file, trials, successes and evaluation wall time."""
    cells: dict[tuple, dict] = {}
    for t in trials:
        key = (t["method"], t["task"], t["level"])
        cell = cells.setdefault(key, dict(method=key[0], task=key[1], level=key[2], disturbance=t.get("disturbance"),
                                          trial_file=_cell_file(Path(), *key).as_posix(), trials=0,
                                          successes=0, wall_s=0.0))
        cell["trials"] += 1
        cell["successes"] += int(bool(t["success"]))
        cell["wall_s"] += float(t.get("wall_s") or 0.0)
    return [dict(c, wall_s=round(c["wall_s"], 1)) for _, c in sorted(cells.items())]


def _earlier_results(out: Path) -> dict:
    """The folder's ``results.json`` from earlier runs (commands, checkpoints, missing methods), where its trials
    are still there; empty otherwise."""
    path = out / "results.json"
    if not path.is_file() or not any((out / "trials").glob("*.jsonl")):
        return {}
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}
    if not isinstance(saved, dict):
        return {}
    return dict(saved, commands=saved.get("commands", [saved["command"]] if "command" in saved else []))


def checked_folder(config: EvaluateConfig) -> tuple[EvaluateConfig, dict, dict[str, str]]:
    """(the resolved config, its checkpoints, their sha256 by ``label/task``), once the output folder's settings
    are checked and recorded (:func:`check_settings`): what an evaluation does before its first trial."""
    config = resolved(config)
    Path(config.out).mkdir(parents=True, exist_ok=True)
    checkpoints, ignored = discover_checkpoints(config.runs, config.checkpoint)
    for path, message in ignored.items():
        print(f"ignored: {message}", file=sys.stderr)
    hashes = {f"{label}/{task}": sha256(path) for (label, task), path in checkpoints.items()
              if label in config.methods and task in config.tasks}
    check_settings(config, hashes)
    return config, checkpoints, hashes


def evaluate(config: EvaluateConfig) -> dict:
    """Run (or finish) the evaluation and write ``results.json`` and the report; returns the results."""

    config, checkpoints, hashes = checked_folder(config)
    out = Path(config.out)
    cells = [(label, task, level) for task in config.tasks for level in config.levels for label in config.methods]
    outcomes = []
    with tqdm(total=len(cells) * config.trials, desc="evaluate", unit="trial") as progress:
        if config.workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(config.workers) as pool:
                jobs = [(config, *cell, checkpoints) for cell in cells]
                for outcome in pool.map(_run_cell_job, jobs):
                    progress.update(config.trials)
                    outcomes.append(outcome)
        else:
            for cell in cells:
                outcomes.append(run_cell(config, *cell, checkpoints, progress))
    missing = {(o["label"], o["task"]): o["missing"] for o in outcomes if "missing" in o}
    for message in dict.fromkeys(missing.values()):
        print(f"skipped: {message}")
    # the folder is the unit: cells filled by earlier runs (other tasks, methods or levels) stay in it
    trials = [t for t in read_trials(out) if t["trial"] < config.trials]
    used = {(t["method"], t["task"]) for t in trials}
    earlier = {} if config.overwrite else _earlier_results(out)
    command = " ".join(["python -m bvcf.evaluate", *sys.argv[1:]])
    cells = dict(earlier.get("checkpoints", {}))
    for (label, task), path in checkpoints.items():
        cell = f"{label}/{task}"
        if cell in hashes and (label, task) in used:
            known = cells.get(cell, {})
            # the training cost of a checkpoint already summarised is kept (reading old curves takes seconds);
            # a summary written before a cost key existed is read again, so that every key is filled
            cost = {k: known[k] for k in TRAINING_COST_KEYS} \
                if known.get("sha256") == hashes[cell] and all(k in known for k in TRAINING_COST_KEYS) \
                else training_cost(path)
            cells[cell] = dict(path=str(path), sha256=hashes[cell], **cost)
    unmet = {(m["method"], m["task"]): m["message"] for m in earlier.get("missing", [])}
    unmet.update(missing)
    results = dict(command=command, commands=list(dict.fromkeys([*earlier.get("commands", []), command])),
                   versions=versions(),
                   config={k: (str(v) if isinstance(v, Path) else v) for k, v in vars(config).items()},
                   checkpoints={cell: cells[cell] for cell in sorted(cells) if tuple(cell.split("/", 1)) in used},
                   missing=[dict(method=m, task=t, message=msg) for (m, t), msg in unmet.items() if (m, t) not in used],
                   trials=trials)
    # the trials themselves stay in trials/*.jsonl: results.json summarises each cell
    atomic_write_json(out / "results.json", dict({k: v for k, v in results.items() if k != "trials"},
                                                 cells=cell_summaries(trials)), indent=1)
    report = write_report(out, results)
    print(f"report: {report}")
    return results


def main(config: EvaluateConfig) -> None:
    evaluate(config)


if __name__ == "__main__":
    run_command(main, EvaluateConfig)
