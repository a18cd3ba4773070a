"""The batched_eval section: evaluation trials per second with ``--num-envs`` 1 and 2 (CPU worker processes),
the privileged expert and IBVS (a policy acting in the driver) on UR5eGrasp-v1, in one run."""

from __future__ import annotations

import time

from bvcf.batched_rollout import EnvSpec, run_episodes
from bvcf.registry import build_policy, method_config
from bvcf.rollout import PrivilegedExpertPolicy

TASK = "UR5eGrasp-v1"


def trials_per_second(num_envs: int, trials: int, resolution: int, method: str) -> tuple[float, float]:
    """(trials/s from the call to the last result, trials/s after the first result: without the workers'
    start-up) over ``trials`` seeds from 90000 (validation seeds)."""
    spec = EnvSpec(TASK, resolution)
    kwargs = dict(env_policy=PrivilegedExpertPolicy) if method == "expert" else \
        dict(policy=build_policy(method, method_config(method, task=TASK)))
    start = time.perf_counter()
    ends = [time.perf_counter() for _ in run_episodes(spec, range(90000, 90000 + trials), num_envs=num_envs,
                                                       **kwargs)]
    total = ends[-1] - start
    warm = (len(ends) - num_envs) / max(ends[-1] - ends[num_envs - 1], 1e-9) if len(ends) > num_envs else float("nan")
    return trials / total, warm


def bench_batched_eval(resolution: int = 64, trials: int = 8) -> dict[str, float]:
    print(f"\n== batched_eval: {TASK}, {trials} trials, rgbd {resolution}x{resolution}, --num-envs 1 vs 2 "
          f"(one worker process per env) ==")
    results = {}
    for method in ("expert", "ibvs"):
        one, one_warm = trials_per_second(1, trials, resolution, method)
        two, two_warm = trials_per_second(2, trials, resolution, method)
        print(f"{method + ' trials/s, 1 env':<40}{one:>8.2f}   after the first trial {one_warm:.2f}")
        print(f"{method + ' trials/s, 2 envs':<40}{two:>8.2f}   x{two / one:.2f} one env; after the first "
              f"trials {two_warm:.2f} (x{two_warm / one_warm:.2f})")
        results.update({f"{method}_trials_per_s_1": one, f"{method}_trials_per_s_2": two})
    return results
