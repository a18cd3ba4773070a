"""ManiSkill's own command-line tools, run on our env ids.

    python -m bvcf.maniskill mani_skill.examples.demo_random_action -e UR5eGrasp-v1 --render-mode none
    python -m bvcf.maniskill mani_skill.examples.benchmarking.gpu_sim -e UR5ePegInsertion-v1 -n 256
    python -m bvcf.maniskill mani_skill.trajectory.replay_trajectory --traj-path demos/.../trajectory.h5

ManiSkill's modules make envs by id with ``gym.make``, and our ids exist only
once ``bvcf`` is imported (it registers the agent and the tasks). This runs
the named ``mani_skill`` module as ``python -m`` would, with every argument
after its name, after that import. (``python -m bvcf.replay`` is the
trajectory replay with the file checked first.)
"""

from __future__ import annotations

import importlib.util
import runpy
import sys

PREFIX = "mani_skill."


def resolve_module(name: str) -> str:
    """The module to run: a ``mani_skill`` module that exists (ValueError naming it otherwise)."""
    if not name.startswith(PREFIX):
        raise ValueError(f"{name!r} is not a ManiSkill module (its name must start with {PREFIX!r}, e.g. "
                         f"mani_skill.examples.demo_random_action)")
    try:
        found = importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        found = False
    if not found:
        raise ValueError(f"no module named {name!r} in this ManiSkill installation")
    return name


def main(argv: list[str] | None = None) -> None:
    from bvcf.cli import report_error

    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        sys.exit(0 if argv else 1)
    try:
        module = resolve_module(argv[0])
    except ValueError as error:
        sys.exit(report_error(error))
    import bvcf  # noqa: F401  registers the agent and our env ids

    sys.argv = [module, *argv[1:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
