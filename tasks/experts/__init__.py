"""Privileged scripted experts, batched over environments."""

from .pick_place import GraspExpert, PickPlaceExpert
from .peg_insertion import PegInsertionExpert

EXPERTS = {"UR5eGrasp-v1": GraspExpert, "UR5ePegInsertion-v1": PegInsertionExpert, "UR5eDynamicOps-v1": PickPlaceExpert}
"""task id -> expert class"""


def run_expert_episode(env, expert, seed: int, max_steps: int | None = None, action_noise: float = 0.0,
                       labels: list | None = None) -> dict:
    """Reset ``env`` with ``seed``, let ``expert`` act until success or the time
    limit, and return the last step's info (num_envs == 1).

    ``action_noise``: std of Gaussian noise added to the expert's translation
    command before it is executed (seeded by ``seed``), while its gripper
    command is open (approaching; none while it holds something, which the
    noise would shake loose). The expert, closed-loop, corrects it, so
    demonstrations cover states off its own path (DART-style). ``labels``, when
    given, receives the expert's clean command of every step (the label
    DART trains on), while the env executes the perturbed one."""
    import torch

    env.reset(seed=seed)
    expert.reset()
    generator = torch.Generator().manual_seed(int(seed))
    for _ in range(max_steps or env.unwrapped.spec.max_episode_steps or env._max_episode_steps):
        action = expert.act()
        if labels is not None:
            labels.append(action.clone())
        if action_noise > 0:
            noise = torch.randn(action[..., :3].shape, generator=generator) * action_noise
            approaching = (action[..., -1:] > 0).float()
            action[..., :3] = (action[..., :3] + approaching * noise.to(action.device)).clamp(-1, 1)
        *_, info = env.step(action)
        if bool(info["success"][0]):
            break
    return info


__all__ = ["EXPERTS", "run_expert_episode", "GraspExpert", "PegInsertionExpert", "PickPlaceExpert"]
