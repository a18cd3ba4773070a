"""ManiSkill robot agents; importing registers them (``ur5e``)."""

from .ur5e import UR5e

__all__ = ["UR5e"]
