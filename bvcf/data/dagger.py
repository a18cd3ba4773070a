"""DAgger rounds: roll the current policy out, label every visited state with the privileged expert's command.

Behaviour cloning learns from the states the expert visits; a policy that
errs a little reaches states no demonstration shows and errs more there
(Ross et al., AISTATS 2011). Each round runs the policy for ``episodes``
episodes and records them in ManiSkill's trajectory format, exactly as
:mod:`bvcf.data.demonstrations` records demonstrations: ``actions`` are the
policy's commands (what was executed), ``expert_actions`` the expert's
command in the same state, which training uses as the label. The expert
acts on the true state, so it labels any state the policy reaches. It runs
with ``follow_state=True``: its approach phases are read from the state the
policy left (above the object, in the descent funnel, jaws at the grasp
point), not from its own timeline, which waits for an alignment only its
own motion gives; after the grasp its phases go on as in a demonstration
(it grasps again when the policy loses the object). It compensates the
action delay (:mod:`bvcf.tasks.experts`). An episode's labelling ends where
the task can no longer succeed (``can_still_succeed``: the peg out of the
hand on insertion): past it the labels would teach an empty gripper to chase
a fallen peg.

A round's folder is complete once ``round.json`` is in it (written last,
atomically); a folder without it is a round that was interrupted and is
collected again from the start, so no labelled episode is lost or doubled.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Optional

import torch
from tensordict import TensorDict
from tqdm import tqdm

from bvcf.data.demonstrations import CONTROL_MODE, store_labels
from bvcf.envs import flatten_observation
from bvcf.files import atomic_write_json
from bvcf.tasks import make_task
from bvcf.tasks.experts import EXPERTS

DAGGER_SEED_BASE = 500_000
"""round r's episodes use seeds DAGGER_SEED_BASE + 10_000 r + k: apart from demonstrations (0, 1, ...),
evaluation (from 100_000) and RL training (from 1_000_000)"""
ROUND_MARKER = "round.json"
TRAJECTORY_NAME = f"trajectory.rgbd.{CONTROL_MODE}.physx_cpu"


def dagger_seed(round_index: int, episode: int) -> int:
    return DAGGER_SEED_BASE + 10_000 * round_index + episode


def check_labellable(task: str) -> None:
    """ValueError unless ``task`` has a privileged expert to label with."""
    if task not in EXPERTS:
        raise ValueError(f"--dagger-rounds needs a privileged expert to label states; {task} has none "
                         f"(experts: {', '.join(EXPERTS)})")


def round_file(run_dir: Path, round_index: int) -> Path:
    return Path(run_dir) / "dagger" / f"round{round_index:02d}" / f"{TRAJECTORY_NAME}.h5"


def round_complete(run_dir: Path, round_index: int) -> bool:
    return (round_file(run_dir, round_index).parent / ROUND_MARKER).is_file()


def collect_round(policy, task: str, run_dir: Path, round_index: int, episodes: int, camera_size: int,
                  device: str = "cpu", disturbance: Optional[str] = None, task_options: Optional[dict] = None) -> Path:
    """Run ``policy`` for ``episodes`` episodes of ``task`` (in the narrowed setting ``task_options``, gym.make
    kwargs, if any) and record them, labelled; returns the file."""
    from mani_skill.utils.wrappers.record import RecordEpisode

    check_labellable(task)
    path = round_file(run_dir, round_index)
    if round_complete(run_dir, round_index):
        return path
    shutil.rmtree(path.parent, ignore_errors=True)  # an interrupted round starts over
    path.parent.mkdir(parents=True)
    kwargs = dict(obs_mode="rgbd", control_mode=CONTROL_MODE, render_mode="rgb_array",
                  camera_width=camera_size, camera_height=camera_size, **(task_options or {}))
    if disturbance is not None:
        kwargs["disturbance"] = disturbance
    env = RecordEpisode(make_task(task, **kwargs), str(path.parent), trajectory_name=TRAJECTORY_NAME,
                        save_video=False, save_on_reset=False, source_type="dagger",
                        source_desc=f"bvcf policy rollouts labelled by {EXPERTS[task].__name__}")
    expert = EXPERTS[task](env, follow_state=True)
    max_steps = env.max_episode_steps
    successes = 0
    was_training = policy.training
    policy.eval()
    try:
        for k in tqdm(range(episodes), desc=f"DAgger round {round_index}", unit="ep", leave=False):
            obs, _ = env.reset(seed=dagger_seed(round_index, k))
            expert.reset()
            policy.reset()
            labels = []
            for _ in range(max_steps):
                labels.append(expert.act().clone())  # the expert's command for the state the policy is in
                flat = flatten_observation(obs)
                td = TensorDict(flat, batch_size=[1]).to(device)
                with torch.no_grad():
                    action = policy.act(td)["action"].to(env.unwrapped.device)
                obs, _, terminated, truncated, info = env.step(action)
                if bool(info["success"][0]):
                    successes += 1
                    break
                if bool(torch.as_tensor(truncated).any()) or not bool(env.unwrapped.can_still_succeed()[0]):
                    break  # the time limit, or a state the expert's label cannot lead to success from
            env.flush_trajectory(save=True)
            store_labels(env, labels)
            env._h5_file.flush()
    finally:
        env.close()
        policy.train(was_training)
    atomic_write_json(path.parent / ROUND_MARKER, dict(round=round_index, episodes=episodes, successes=successes,
                                                       seeds=[dagger_seed(round_index, k) for k in range(episodes)]))
    return path
