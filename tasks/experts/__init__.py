"""Privileged scripted experts, batched over environments."""

from .grasp import GraspExpert

__all__ = ["GraspExpert"]
