"""Privileged scripted experts, batched over environments."""

from .grasp import GraspExpert
from .peg_insertion import PegInsertionExpert

EXPERTS = {"UR5eGrasp-v1": GraspExpert, "UR5ePegInsertion-v1": PegInsertionExpert}
"""task id -> expert class"""

__all__ = ["EXPERTS", "GraspExpert", "PegInsertionExpert"]
