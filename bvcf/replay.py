"""ManiSkill's trajectory replay with our tasks registered.

    python -m bvcf.replay --traj-path demos/UR5ePegInsertion-v1/trajectory.state.pd_ee_delta_pose.physx_cpu.h5

takes every option of ``python -m mani_skill.trajectory.replay_trajectory``
(``--use-env-states``, ``-o rgbd --save-traj`` to render observations of a
state-only collection, ...). ManiSkill's own command cannot make our env ids
because it never imports ``bvcf``. The file is checked first: it and its
``.json`` must exist, and it must hold its own data (no external links).
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py

from bvcf.files import hdf5_external_reference


def check_trajectory_file(path: Path) -> None:
    """FileNotFoundError or ValueError naming ``path`` when it cannot be replayed safely."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such trajectory file")
    if not path.with_suffix(".json").is_file():
        raise FileNotFoundError(f"{path.with_suffix('.json')}: no such file (ManiSkill's replay needs the .json "
                                f"beside the .h5)")
    try:
        with h5py.File(path, "r") as f:
            unsafe = hdf5_external_reference(f)
    except OSError as error:
        raise ValueError(f"{path}: not an HDF5 trajectory file ({error})") from None
    if unsafe is not None:
        raise ValueError(f"{path}: refused, {unsafe} (a trajectory file must hold its own data)")


def main() -> None:
    import bvcf  # noqa: F401  registers the tasks
    from mani_skill.trajectory.replay_trajectory import main as replay, parse_args

    from bvcf.cli import report_error

    args = parse_args()
    try:
        check_trajectory_file(args.traj_path)
    except (OSError, ValueError) as error:
        sys.exit(report_error(error))
    replay(args)


if __name__ == "__main__":
    main()
