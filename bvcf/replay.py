"""ManiSkill's trajectory replay with our tasks registered.

    python -m bvcf.replay --traj-path demos/UR5ePegInsertion-v1/trajectory.state.pd_ee_delta_pose.physx_cpu.h5

takes every option of ``python -m mani_skill.trajectory.replay_trajectory``
(``--use-env-states``, ``-o rgbd --save-traj`` to render observations of a
state-only collection, ...). ManiSkill's own command cannot make our env ids
because it never imports ``bvcf``.
"""

import bvcf  # noqa: F401  registers the tasks
from mani_skill.trajectory.replay_trajectory import main, parse_args

if __name__ == "__main__":
    main(parse_args())
