"""UR5e ManiSkill tasks; importing registers their env ids."""

from .base import UR5eTableEnv, UR5eTableSandboxEnv
from .grasp import UR5eGraspEnv
from .peg_insertion import UR5ePegInsertionEnv
from .dynamic_ops import UR5eDynamicOpsEnv

TASK_IDS = ("UR5eGrasp-v1", "UR5ePegInsertion-v1", "UR5eDynamicOps-v1")
"""the tasks of the paper's evaluation"""


def make_task(task_id: str, **kwargs):
    """``gym.make`` for one of ``TASK_IDS``, with an error listing them for any other id."""
    import gymnasium as gym

    if task_id not in TASK_IDS:
        raise ValueError(f"unknown task id {task_id!r}; our tasks: {', '.join(TASK_IDS)}")
    return gym.make(task_id, **kwargs)


def task_class(task_id: str) -> type:
    """The env class registered under ``task_id`` (its ``instruction``, ``goal_position``, ...)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    if task_id not in REGISTERED_ENVS:
        raise ValueError(f"unknown task id {task_id!r}; our tasks: {', '.join(TASK_IDS)}")
    return REGISTERED_ENVS[task_id].cls


__all__ = ["TASK_IDS", "make_task", "task_class", "UR5eTableEnv", "UR5eTableSandboxEnv", "UR5eGraspEnv", "UR5ePegInsertionEnv", "UR5eDynamicOpsEnv"]
