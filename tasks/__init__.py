"""UR5e ManiSkill tasks; importing registers their env ids."""

from .base import UR5eTableEnv, UR5eTableSandboxEnv
from .grasp import UR5eGraspEnv
from .peg_insertion import UR5ePegInsertionEnv
from .dynamic_ops import UR5eDynamicOpsEnv

TASK_IDS = ("UR5eGrasp-v1", "UR5ePegInsertion-v1", "UR5eDynamicOps-v1")
"""the tasks of the paper's evaluation"""

__all__ = ["TASK_IDS", "UR5eTableEnv", "UR5eTableSandboxEnv", "UR5eGraspEnv", "UR5ePegInsertionEnv", "UR5eDynamicOpsEnv"]
