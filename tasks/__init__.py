"""UR5e ManiSkill tasks; importing registers their env ids."""

from .base import UR5eTableEnv, UR5eTableSandboxEnv
from .grasp import UR5eGraspEnv
from .peg_insertion import UR5ePegInsertionEnv

__all__ = ["UR5eTableEnv", "UR5eTableSandboxEnv", "UR5eGraspEnv", "UR5ePegInsertionEnv"]
