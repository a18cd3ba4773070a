"""Privileged scripted experts, batched over environments."""

from .pick_place import GraspExpert, PickPlaceExpert
from .peg_insertion import PegInsertionExpert

EXPERTS = {"UR5eGrasp-v1": GraspExpert, "UR5ePegInsertion-v1": PegInsertionExpert, "UR5eDynamicOps-v1": PickPlaceExpert}
"""task id -> expert class"""


def run_expert_episode(env, expert, seed: int, max_steps: int | None = None) -> dict:
    """Reset ``env`` with ``seed``, let ``expert`` act until success or the time
    limit, and return the last step's info (num_envs == 1)."""
    env.reset(seed=seed)
    expert.reset()
    for _ in range(max_steps or env.unwrapped.spec.max_episode_steps or env._max_episode_steps):
        *_, info = env.step(expert.act())
        if bool(info["success"][0]):
            break
    return info

__all__ = ["EXPERTS", "run_expert_episode", "GraspExpert", "PegInsertionExpert", "PickPlaceExpert"]
