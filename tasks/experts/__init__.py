"""Privileged scripted experts, batched over environments."""

from bvcf.tasks import make_task

from .pick_place import GraspExpert, PickPlaceExpert
from .peg_insertion import PegInsertionExpert

EXPERTS = {"UR5eGrasp-v1": GraspExpert, "UR5ePegInsertion-v1": PegInsertionExpert, "UR5eDynamicOps-v1": PickPlaceExpert}
"""task id -> expert class"""
EXPERT_REVISIONS = {"UR5eDynamicOps-v1": 2}
"""task id -> the revision of its expert's behaviour, where it changed after demonstrations were first collected
(2: the pick-and-place expert centres its open jaws on a released object near them and closes, instead of rising);
a collection records it, and demonstrations of another revision are not reused (1 where not listed)"""


def expert_revision(task: str) -> int:
    """The revision of ``task``'s expert (:data:`EXPERT_REVISIONS`, 1 where not listed)."""
    return EXPERT_REVISIONS.get(task, 1)


def run_expert_episode(env, expert, seed: int, max_steps: int | None = None, action_noise: float = 0.0,
                       labels: list | None = None, hold_steps: int = 0, observations: list | None = None,
                       yaw_noise: float = 0.0) -> dict:
    """Reset ``env`` with ``seed``, let ``expert`` act until success or the time
    limit, and return the last step's info (num_envs == 1).

    ``action_noise``: std of Gaussian noise added to the expert's translation
    command before it is executed (seeded by ``seed``), while its gripper
    command is open (approaching; none while it holds something, which the
    noise would shake loose). The expert, closed-loop, corrects it, so
    demonstrations cover states off its own path (DART-style). ``labels``, when
    given, receives the expert's clean command of every step (the label
    DART trains on), while the env executes the perturbed one. ``yaw_noise``: std of Gaussian noise on the
    rotation command about the vertical (normalised units), at every step, held or not: a turn does not shake a
    held body loose as a push does, and a task that starts holding (insertion) gets no translation noise, so
    without it its demonstrations meet the target already turned right and never show a turn left to make near
    it. ``hold_steps``: the expert goes on acting this
    many steps after the first success (holding still, on a task that ends holding), within the time limit;
    the returned info is the last step's. ``observations``, when given, receives the observation each step's
    command was computed in (the env's, as ``reset`` and ``step`` return it)."""
    import torch

    obs, _ = env.reset(seed=seed)
    expert.reset()
    generator = torch.Generator().manual_seed(int(seed))
    succeeded_at = None
    for step in range(max_steps or env.unwrapped.spec.max_episode_steps or env._max_episode_steps):
        action = expert.act()
        if observations is not None:
            observations.append(obs)
        if labels is not None:
            labels.append(action.clone())
        if action_noise > 0:
            noise = torch.randn(action[..., :3].shape, generator=generator) * action_noise
            approaching = (action[..., -1:] > 0).float()
            action[..., :3] = (action[..., :3] + approaching * noise.to(action.device)).clamp(-1, 1)
        if yaw_noise > 0:  # drawn after the translation's, so the translation noise of a seed stays as it was
            turn = torch.randn(action[..., 5].shape, generator=generator) * yaw_noise
            action[..., 5] = (action[..., 5] + turn.to(action.device)).clamp(-1, 1)
        obs, *_, info = env.step(action)
        if bool(info["success"][0]):
            if succeeded_at is None:
                succeeded_at = step
            if step - succeeded_at >= hold_steps:
                break
    return info


def expert_reference(task: str, seed: int, disturbance=None, **kwargs):
    """(R, 3) TCP positions of the task's privileged expert on ``seed`` (and the disturbance level's draws), one
    per control step before its action, up to the step it succeeds or the time limit: the reference of
    :func:`bvcf.tasks.base.time_aligned_error`. Runs without cameras (``state_dict``)."""
    import numpy as np

    if disturbance is not None:
        kwargs["disturbance"] = disturbance
    env = make_task(task, obs_mode="state_dict", control_mode="pd_ee_delta_pose", **kwargs)
    expert = EXPERTS[task](env)
    positions = []
    try:
        env.reset(seed=seed)
        expert.reset()
        for _ in range(env._max_episode_steps):
            positions.append(env.unwrapped.agent.tcp_pose.p[0].cpu().numpy().copy())
            *_, info = env.step(expert.act())
            if bool(info["success"][0]):
                break
    finally:
        env.close()
    return np.stack(positions)


__all__ = ["EXPERTS", "EXPERT_REVISIONS", "expert_revision", "expert_reference", "run_expert_episode", "GraspExpert", "PegInsertionExpert", "PickPlaceExpert"]
