"""``python -m bvcf.bench``: every section, or one with ``--only`` (see :mod:`bvcf.bench`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

from bvcf.cli import run_command


@dataclass
class BenchConfig:
    only: Optional[Literal["capture", "env_steps", "policy", "methods", "closed_loop", "batched_eval",
                           "web_open"]] = None
    """run one section only"""
    resolution: int = 128
    repeats: int = 100
    steps: int = 200
    """env steps per measurement (env_steps)"""
    num_envs: int = 1
    sim_backend: str = "physx_cpu"


def main(cfg: BenchConfig) -> None:
    from .batched_eval import bench_batched_eval
    from .capture import bench_capture
    from .closed_loop import bench_closed_loop
    from .env_steps import bench_env_steps
    from .methods import bench_methods
    from .policy import bench_policy
    from .web_open import bench_web_open

    sections = {"capture": lambda: bench_capture(cfg.resolution, cfg.repeats),
                "env_steps": lambda: bench_env_steps(cfg.resolution, cfg.steps, cfg.num_envs, cfg.sim_backend),
                "policy": lambda: bench_policy(64, cfg.repeats),
                "methods": lambda: bench_methods(64),
                "closed_loop": lambda: bench_closed_loop(cfg.resolution, cfg.steps),
                "batched_eval": lambda: bench_batched_eval(),
                "web_open": lambda: bench_web_open()}
    for name, run in sections.items():
        if cfg.only in (None, name):
            run()


if __name__ == "__main__":
    run_command(main, BenchConfig)
