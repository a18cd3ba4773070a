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


def setting_options(task_id: str, objects=None, pose_scale: float = 1.0) -> dict:
    """The ``gym.make`` kwargs of a narrowed setting of a tabletop-object task (``UR5eGrasp-v1``,
    ``UR5eDynamicOps-v1``): ``objects`` (names to draw from) and ``pose_scale`` (of the placement ranges), each
    only when it differs from the task's own; ValueError for another task or a bad value."""
    from .tabletop import TabletopObjectEnv

    options = {}
    if objects:
        options["objects"] = tuple(objects)
    if pose_scale != 1.0:
        options["pose_scale"] = float(pose_scale)
    if not options:
        return options
    cls = task_class(task_id)
    if not issubclass(cls, TabletopObjectEnv):
        raise ValueError(f"--objects / --pose-scale narrow the tabletop-object tasks (UR5eGrasp-v1, "
                         f"UR5eDynamicOps-v1), not {task_id}")
    names = [o.name for o in cls.object_pool]
    unknown = [name for name in options.get("objects", ()) if name not in names]
    if unknown:
        raise ValueError(f"--objects: unknown {', '.join(unknown)}; {task_id} has {', '.join(names)}")
    if not 0.0 <= options.get("pose_scale", 1.0) <= 1.0:
        raise ValueError(f"--pose-scale must be in [0, 1], got {pose_scale}")
    return options


def setting_suffix(options: dict) -> str:
    """A folder-name suffix naming a narrowed setting ('' for the task's own)."""
    parts = ["+".join(options["objects"])] if "objects" in options else []
    if "pose_scale" in options:
        parts.append(f"pose{options['pose_scale']:g}")
    return "".join(f"-{part}" for part in parts)


def task_class(task_id: str) -> type:
    """The env class registered under ``task_id`` (its ``instruction``, ``goal_position``, ...)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    if task_id not in REGISTERED_ENVS:
        raise ValueError(f"unknown task id {task_id!r}; our tasks: {', '.join(TASK_IDS)}")
    return REGISTERED_ENVS[task_id].cls


__all__ = ["TASK_IDS", "make_task", "setting_options", "setting_suffix", "task_class", "UR5eTableEnv", "UR5eTableSandboxEnv", "UR5eGraspEnv", "UR5ePegInsertionEnv", "UR5eDynamicOpsEnv"]
