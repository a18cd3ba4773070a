"""Benchmarks (``python -m bvcf.bench``), one module per section; every figure is printed next to a baseline
measured in the same run.

    python -m bvcf.bench                  # all
    python -m bvcf.bench --only capture   # one section

capture: time per 128x128 RGB-D capture of the UR5e on its table (scene
camera, through ManiSkill) next to a bare SAPIEN scene's capture (one box,
one camera) and ManiSkill's stock Panda scene (PickCube-v1), as ratios.

env_steps: env steps/s of each task with obs_mode ``state`` and ``rgbd``
(both cameras at the resolution), random actions, each task's default
disturbance, next to ManiSkill's PickCube-v1 in the same obs mode, as
ratios. ``--sim-backend physx_cuda --num-envs 64`` measures the GPU-batched
path where a GPU exists.

policy: BVCF inference latency (median ms of ``act``, 64 x 64 RGB-D) at
batch 1 and 64, against a 3-layer MLP on the same proprioceptive input as
the floor, and training samples/s (16 windows x 8 steps per step).

methods: inference latency of every registered method side by side (median
ms at batch 1 and 64, 64 x 64 RGB-D), as ratios to BVCF. A method that
plans action chunks (``replan_every`` > 1: Diffusion Policy) is measured per
replanning (one sampling of a chunk) and per control step (a replanning
every ``replan_every`` steps).

closed_loop: one env of UR5eGrasp-v1 with both cameras at the resolution
(rgbd), BVCF (freshly initialised) acting on the wrist images: the
closed-loop rate (simulation, rendering and the policy together, the loop
of ``bvcf.evaluate``, no recording) next to the bare env's steps/s with
random actions and the policy's own rate on the same observations, measured
in the same run. Target: >= 100 closed-loop steps/s at 128 x 128.

batched_eval: evaluation trials/s of UR5eGrasp-v1 with ``--num-envs`` 1 and 2
(one worker process per env on the CPU), the privileged expert and IBVS,
with and without the workers' start-up.

web_open: seconds for the web app to open a 3000-step recording (read it
and put its first step in the scene, plots and images), next to reading the
same file's arrays with h5py alone. Target: <= 3 s.
"""

from .timing import median_seconds, observation_batch

__all__ = ["median_seconds", "observation_batch"]
