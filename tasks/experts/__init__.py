"""Privileged scripted experts, batched over environments."""

from .pick_place import GraspExpert, PickPlaceExpert
from .peg_insertion import PegInsertionExpert

EXPERTS = {"UR5eGrasp-v1": GraspExpert, "UR5ePegInsertion-v1": PegInsertionExpert, "UR5eDynamicOps-v1": PickPlaceExpert}
"""task id -> expert class"""

__all__ = ["EXPERTS", "GraspExpert", "PegInsertionExpert", "PickPlaceExpert"]
