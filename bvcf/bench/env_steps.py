"""The env_steps section: env steps/s of each task next to PickCube-v1 in the same obs mode.

On the CPU the envs of one obs mode are stepped in turns, ``CHUNK`` steps at a time, so that a load that
comes and goes on a shared machine falls on all of them alike and the ratios to PickCube-v1 hold; the GPU
simulation runs one env per process, so there each env runs its steps in one go."""

from __future__ import annotations

import time

import gymnasium as gym

import bvcf  # noqa: F401
from bvcf.tasks import TASK_IDS

CHUNK = 25
"""steps per turn of an env on the CPU"""


class _Stepper:
    """One env stepped with random actions (reset at an episode's end when it is a single env), timing only
    the steps."""

    def __init__(self, env_id: str, obs_mode: str, num_envs: int, sim_backend: str, **kwargs):
        self.env = gym.make(env_id, obs_mode=obs_mode, num_envs=num_envs, sim_backend=sim_backend, **kwargs)
        self.num_envs, self.steps, self.seconds, self.resets = num_envs, 0, 0.0, 0
        self.env.action_space.seed(0)
        self.env.reset(seed=0)
        for _ in range(5):
            self.env.step(self.env.action_space.sample())

    def run(self, steps: int) -> None:
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = self.env.step(self.env.action_space.sample())
            if self.num_envs == 1 and bool((terminated | truncated).any()):
                self.resets += 1
                self.env.reset(seed=self.resets)
        self.seconds += time.perf_counter() - start
        self.steps += steps

    @property
    def rate(self) -> float:
        return self.steps * self.num_envs / self.seconds

    def close(self) -> None:
        self.env.close()


def env_steps_per_second(env_id: str, obs_mode: str, steps: int, num_envs: int, sim_backend: str,
                         **kwargs) -> float:
    stepper = _Stepper(env_id, obs_mode, num_envs, sim_backend, **kwargs)
    try:
        stepper.run(steps)
        return stepper.rate
    finally:
        stepper.close()


def interleaved_rates(specs: dict[str, dict], obs_mode: str, steps: int) -> dict[str, float]:
    """Steps/s of several CPU envs (name -> gym.make kwargs) stepped in turns of ``CHUNK`` steps."""
    steppers = {name: _Stepper(name, obs_mode, 1, "physx_cpu", **kwargs) for name, kwargs in specs.items()}
    try:
        done = 0
        while done < steps:
            turn = min(CHUNK, steps - done)
            for stepper in steppers.values():
                stepper.run(turn)
            done += turn
        return {name: stepper.rate for name, stepper in steppers.items()}
    finally:
        for stepper in steppers.values():
            stepper.close()


def bench_env_steps(resolution: int = 128, steps: int = 200, num_envs: int = 1,
                    sim_backend: str = "physx_cpu") -> dict[str, float]:
    results: dict[str, float] = {}
    together = sim_backend == "physx_cpu" and num_envs == 1
    print(f"\n== env_steps: steps/s, random actions, {steps} steps x {num_envs} envs, {sim_backend}, "
          f"cameras {resolution}x{resolution}" + (f", the envs in turns of {CHUNK} steps" if together else "")
          + " ==")
    print(f"{'task':<24}{'obs':>7}{'steps/s':>10}{'x PickCube':>12}")
    for obs_mode in ("state", "rgbd"):
        specs = {"PickCube-v1": dict(sensor_configs=dict(width=resolution, height=resolution))}
        specs.update({task: dict(camera_width=resolution, camera_height=resolution) for task in TASK_IDS})
        if together:
            rates = interleaved_rates(specs, obs_mode, steps)
        else:
            rates = {name: env_steps_per_second(name, obs_mode, steps, num_envs, sim_backend, **kwargs)
                     for name, kwargs in specs.items()}
        baseline = rates["PickCube-v1"]
        for name, rate in rates.items():
            results[f"{name}/{obs_mode}"] = rate
            label = "PickCube-v1 (Panda)" if name == "PickCube-v1" else name
            print(f"{label:<24}{obs_mode:>7}{rate:>10.1f}{rate / baseline:>12.2f}")
    return results
