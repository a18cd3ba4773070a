"""Success of the scripted experts over seeds and disturbance levels.

    python -m bvcf.tasks.experts --seeds 100 --levels none moderate strong

prints, per task and level: success rate with its 95% Wilson interval, mean
completion time and trajectory error of the successful episodes, and the
robustness (success under strong / success under none) when both ran.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import binomtest
from tqdm import tqdm

import bvcf  # noqa: F401
from bvcf.tasks import TASK_IDS, make_task
from bvcf.tasks.experts import EXPERTS, run_expert_episode


def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    interval = binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    return interval.low, interval.high


def run_expert(task: str, level: str, seeds: range) -> dict:
    env = make_task(task, obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance=level)
    expert = EXPERTS[task](env)
    outcomes, times, errors, failed = [], [], [], []
    for seed in tqdm(seeds, desc=f"{task} {level}", leave=False):
        info = run_expert_episode(env, expert, seed)
        success = bool(info["success"][0])
        outcomes.append(success)
        if success:
            times.append(float(info["completion_time"][0]))
            errors.append(float(info["path_deviation"][0]))
        else:
            failed.append(seed)
    env.close()
    return dict(successes=sum(outcomes), n=len(outcomes), time=float(np.mean(times)) if times else float("nan"),
                error=float(np.mean(errors)) if errors else float("nan"), failed=failed)


@dataclass
class ExpertCheckConfig:
    seeds: int = 100
    seed_start: int = 0
    levels: list[str] = field(default_factory=lambda: ["moderate"])
    tasks: list[str] = field(default_factory=lambda: list(TASK_IDS))


def main(config: ExpertCheckConfig) -> dict:
    seeds = range(config.seed_start, config.seed_start + config.seeds)
    results = {(t, lv): run_expert(t, lv, seeds) for t in config.tasks for lv in config.levels}
    print(f"\n{'task':<22}{'level':<10}{'success':>9}{'95% CI':>16}{'time s':>8}{'traj mm':>9}  failed seeds")
    for (task, level), r in results.items():
        low, high = wilson_interval(r["successes"], r["n"])
        print(f"{task:<22}{level:<10}{r['successes']:>5}/{r['n']:<3}{f'[{low:.2f}, {high:.2f}]':>16}"
              f"{r['time']:>8.2f}{r['error']:>9.1f}  {r['failed'] or '-'}")
    for task in config.tasks:
        if (task, "none") in results and (task, "strong") in results:
            none, strong = results[(task, "none")], results[(task, "strong")]
            ratio = (strong["successes"] / strong["n"]) / max(none["successes"] / none["n"], 1e-9)
            print(f"robustness {task}: success(strong) / success(none) = {ratio:.2f}")
    return results


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, ExpertCheckConfig)
