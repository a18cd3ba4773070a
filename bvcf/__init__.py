"""Bidirectional Vision-Control Fusion (BVCF) on ManiSkill 3.

Importing :mod:`bvcf` registers the UR5e agent (``ur5e``) and our task ids
with ManiSkill, so ``gym.make("UR5eTable-v1")`` works afterwards.
"""

import bvcf.agents  # noqa: F401  (registers the ur5e agent)
import bvcf.tasks  # noqa: F401  (registers the task ids)

__version__ = "0.1.0"
