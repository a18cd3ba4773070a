"""Benchmarks; every figure is printed next to a baseline measured in the same run.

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

web_open: seconds for the web app to open a 3000-step recording (read it
and put its first step in the scene, plots and images), next to reading the
same file's arrays with h5py alone. Target: <= 3 s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Literal, Optional

import gymnasium as gym
import numpy as np
import sapien

import bvcf  # noqa: F401
from bvcf.tasks.base import SCENE_CAMERA_EYE, SCENE_CAMERA_FOVY, SCENE_CAMERA_TARGET, SCENE_CAMERA_UID
from mani_skill.utils import sapien_utils


def median_seconds(fn: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def bare_sapien_capture(resolution: int) -> Callable[[], object]:
    """A scene with one lit box and one camera (our scene camera's pose and
    intrinsics), with ManiSkill's default
    ("minimal") shader and picture formats: the floor of what a capture costs."""
    from mani_skill.render.shaders import PREBUILT_SHADER_CONFIGS, set_shader_pack

    set_shader_pack(PREBUILT_SHADER_CONFIGS["minimal"])
    scene = sapien.Scene()
    scene.set_ambient_light([0.4, 0.4, 0.4])
    scene.add_directional_light([0.3, 0.5, -1.0], [0.9, 0.9, 0.9])
    builder = scene.create_actor_builder()
    builder.add_box_visual(half_size=[0.1, 0.1, 0.1])
    builder.build_static()
    camera = scene.add_camera("camera", resolution, resolution, SCENE_CAMERA_FOVY, 0.01, 4.0)
    camera.set_entity_pose(sapien_utils.look_at(SCENE_CAMERA_EYE, SCENE_CAMERA_TARGET).sp)

    def capture():
        scene.update_render()
        camera.take_picture()
        return camera.get_picture("Color"), camera.get_picture("PositionSegmentation")

    return capture


def maniskill_capture(env_id: str, camera_uid: str, resolution: int, **kwargs) -> tuple[Callable[[], object], gym.Env]:
    env = gym.make(env_id, obs_mode="rgbd", **kwargs)
    env.reset(seed=0)
    unwrapped = env.unwrapped
    camera = unwrapped._sensors[camera_uid]

    def capture():
        unwrapped.scene.update_render()
        camera.capture()
        return camera.get_obs(rgb=True, depth=True)

    return capture, env


def bench_capture(resolution: int = 128, repeats: int = 100) -> dict[str, float]:
    bare = median_seconds(bare_sapien_capture(resolution), repeats)
    ur5e_fn, ur5e_env = maniskill_capture("UR5eTable-v1", SCENE_CAMERA_UID, resolution,
                                          camera_width=resolution, camera_height=resolution)
    ur5e = median_seconds(ur5e_fn, repeats)
    ur5e_env.close()
    panda_fn, panda_env = maniskill_capture("PickCube-v1", "base_camera", resolution,
                                            sensor_configs=dict(width=resolution, height=resolution))
    panda = median_seconds(panda_fn, repeats)
    panda_env.close()
    print(f"\n== capture: one {resolution}x{resolution} RGB-D frame, median of {repeats} ==")
    print(f"{'scene':<34}{'ms/frame':>10}{'x bare':>9}")
    for name, value in (("bare SAPIEN scene (1 box)", bare), ("UR5e on table (UR5eTable-v1)", ur5e),
                        ("Panda, ManiSkill PickCube-v1", panda)):
        print(f"{name:<34}{value * 1e3:>10.2f}{value / bare:>9.1f}")
    print(f"target: UR5e / bare <= 2  ->  measured {ur5e / bare:.2f}")
    return dict(bare_s=bare, ur5e_s=ur5e, panda_s=panda, ur5e_ratio=ur5e / bare, panda_ratio=panda / bare)


def env_steps_per_second(env_id: str, obs_mode: str, steps: int, num_envs: int, sim_backend: str,
                         **kwargs) -> float:
    env = gym.make(env_id, obs_mode=obs_mode, num_envs=num_envs, sim_backend=sim_backend, **kwargs)
    env.action_space.seed(0)
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    start = time.perf_counter()
    for i in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if num_envs == 1 and bool((terminated | truncated).any()):
            env.reset(seed=i + 1)
    elapsed = time.perf_counter() - start
    env.close()
    return steps * num_envs / elapsed


def bench_env_steps(resolution: int = 128, steps: int = 200, num_envs: int = 1,
                    sim_backend: str = "physx_cpu") -> dict[str, float]:
    from bvcf.tasks import TASK_IDS

    results: dict[str, float] = {}
    print(f"\n== env_steps: steps/s, random actions, {steps} steps x {num_envs} envs, {sim_backend}, "
          f"cameras {resolution}x{resolution} ==")
    print(f"{'task':<24}{'obs':>7}{'steps/s':>10}{'x PickCube':>12}")
    for obs_mode in ("state", "rgbd"):
        camera = dict(sensor_configs=dict(width=resolution, height=resolution))
        baseline = env_steps_per_second("PickCube-v1", obs_mode, steps, num_envs, sim_backend, **camera)
        print(f"{'PickCube-v1 (Panda)':<24}{obs_mode:>7}{baseline:>10.1f}{1.0:>12.2f}")
        results[f"PickCube-v1/{obs_mode}"] = baseline
        for task in TASK_IDS:
            rate = env_steps_per_second(task, obs_mode, steps, num_envs, sim_backend,
                                        camera_width=resolution, camera_height=resolution)
            results[f"{task}/{obs_mode}"] = rate
            print(f"{task:<24}{obs_mode:>7}{rate:>10.1f}{rate / baseline:>12.2f}")
    return results


def _observation_batch(batch: int, size: int):
    import torch
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(0)
    intrinsic = torch.tensor([[size * 0.9, 0, size / 2], [0, size * 0.9, size / 2], [0, 0, 1.0]])
    extrinsic = torch.tensor([[1.0, 0, 0, 0.1], [0, -1, 0, 0.0], [0, 0, -1, 0.4]])
    return TensorDict(
        rgb=torch.randint(0, 255, (batch, size, size, 3), generator=g, dtype=torch.uint8),
        depth=torch.randint(200, 600, (batch, size, size, 1), generator=g).to(torch.int16),
        intrinsic=intrinsic.expand(batch, 3, 3).clone(), extrinsic=extrinsic.expand(batch, 3, 4).clone(),
        qpos=torch.randn(batch, 8, generator=g), qvel=torch.randn(batch, 8, generator=g),
        tcp_pose=torch.randn(batch, 7, generator=g), ft_wrench=torch.randn(batch, 6, generator=g),
        object_estimate=torch.randn(batch, 7, generator=g), batch_size=[batch])


def bench_policy(resolution: int = 64, repeats: int = 50) -> dict[str, float]:
    import torch

    from bvcf.envs import PROPRIO_SIZES, state_size
    from bvcf.model.policy import BVCFPolicy

    torch.manual_seed(0)
    policy = BVCFPolicy().eval()
    mlp = torch.nn.Sequential(torch.nn.Linear(state_size(PROPRIO_SIZES), 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
                              torch.nn.Linear(256, 7))
    results = {}
    print(f"\n== policy: inference, {resolution}x{resolution} RGB-D, median of {repeats}, "
          f"{torch.get_num_threads()} threads ==")
    print(f"{'batch':>6}{'BVCF ms':>10}{'Hz':>9}{'MLP ms':>9}{'x MLP':>8}")
    for batch in (1, 64):
        obs = _observation_batch(batch, resolution)
        state = torch.cat([obs["qpos"], obs["qvel"], obs["tcp_pose"], obs["ft_wrench"]], -1)

        policy.reset()
        with torch.no_grad():  # warm-up fills the LSTM's memory window: the steady state of a rollout
            bvcf = median_seconds(lambda: policy.act(obs), repeats, warmup=policy.config.memory + 2)
            floor = median_seconds(lambda: mlp(state), repeats)
        results[f"act_ms_batch{batch}"] = bvcf * 1e3
        print(f"{batch:>6}{bvcf * 1e3:>10.2f}{batch / bvcf:>9.0f}{floor * 1e3:>9.3f}{bvcf / floor:>8.0f}")
    from tensordict import TensorDict

    policy.train()
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-4)
    windows, steps = 16, 8
    obs = _observation_batch(windows * steps, resolution).reshape(windows, steps)
    batch = TensorDict(observation=obs, action=torch.rand(windows, steps, 7) * 2 - 1, batch_size=[windows, steps])

    def train_step():
        loss = policy.loss(batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    seconds = median_seconds(train_step, max(5, repeats // 5), warmup=2)
    results["train_samples_per_s"] = windows * steps / seconds
    print(f"training: {windows * steps / seconds:.0f} samples/s ({seconds * 1e3:.0f} ms per step of "
          f"{windows}x{steps})")
    print(f"target: >= 500 Hz at batch 1  ->  measured {1e3 / results['act_ms_batch1']:.0f} Hz")
    return results


def bench_closed_loop(resolution: int = 128, steps: int = 200) -> dict[str, float]:
    import torch

    from bvcf.envs import ManiSkillTorchRLEnv
    from bvcf.model.policy import BVCFPolicy
    from bvcf.rollout import run_episode

    task = "UR5eGrasp-v1"
    print(f"\n== closed_loop: {task}, one env, rgbd {resolution}x{resolution}, BVCF on the wrist camera's "
          f"images, {torch.get_num_threads()} threads ==")
    bare = env_steps_per_second(task, "rgbd", steps, 1, "physx_cpu", camera_width=resolution,
                                camera_height=resolution)
    torch.manual_seed(0)
    policy = BVCFPolicy().eval()
    env = ManiSkillTorchRLEnv(task, camera_size=resolution, seed=0)

    done, wall, timings, seed = 0, 0.0, {}, 0
    run_episode(env, policy, seed, timings={})  # warm-up
    while done < steps:
        seed += 1
        start = time.perf_counter()
        _, _, ran = run_episode(env, policy, seed, timings=timings)
        wall += time.perf_counter() - start
        done += ran
    env.close()
    closed = done / wall
    policy_hz = done / timings["policy_s"]
    print(f"{'closed loop steps/s':<28}{closed:>8.1f}")
    print(f"{'bare env steps/s (random)':<28}{bare:>8.1f}   closed loop x{closed / bare:.2f}")
    print(f"{'policy act Hz (in the loop)':<28}{policy_hz:>8.1f}   share of the loop's time "
          f"{timings['policy_s'] / wall:.0%}")
    print(f"target: >= 100 closed-loop steps/s  ->  measured {closed:.0f}")
    return dict(closed_loop_steps_per_s=closed, env_steps_per_s=bare, policy_hz=policy_hz)


def bench_methods(resolution: int = 64, repeats: int = 20) -> dict[str, float]:
    import torch

    from bvcf.registry import METHODS, build_policy, method_config

    torch.manual_seed(0)
    rows: list[tuple[str, Callable[[int], Callable[[], object]], float]] = []

    def stepper(policy, warmup_steps: int = 10):
        def make(batch):
            obs = _observation_batch(batch, resolution)
            policy.reset()
            for _ in range(warmup_steps):
                policy.act(obs)
            return lambda: policy.act(obs)
        return make

    for name in METHODS:
        try:
            policy = build_policy(name, method_config(name)).eval()
        except ImportError as error:  # an optional extra that is not installed
            print(f"{name}: skipped ({error})")
            continue
        if policy.replan_every > 1:  # an action chunk: one inference serves replan_every steps
            def make(batch, policy=policy):
                obs = _observation_batch(batch, resolution)

                def replan():
                    policy.reset()  # an empty queue: this act infers a chunk
                    return policy.act(obs)
                return replan
            rows.append((f"{name}, per replanning", make, 1.0))
            rows.append((f"{name}, per step (1/{policy.replan_every} of a replanning)", make,
                         1.0 / policy.replan_every))
        else:
            rows.append((name, stepper(policy), 1.0))
    results = {}
    print(f"\n== methods: inference, {resolution}x{resolution} RGB-D, median ms, {torch.get_num_threads()} threads ==")
    print(f"{'method':<42}{'batch 1':>9}{'x BVCF':>8}{'batch 64':>10}{'x BVCF':>8}")
    reference = {}
    with torch.no_grad():
        for label, make, share in rows:
            cells = []
            for batch in (1, 64):
                ms = median_seconds(make(batch), repeats if batch == 1 else max(3, repeats // 4), warmup=1) * 1e3 * share
                reference.setdefault(batch, ms)  # the first row is BVCF
                results[f"{label} batch{batch}"] = ms
                cells.append(f"{ms:>9.2f}{ms / reference[batch]:>8.2f}")
            print(f"{label:<42}" + "".join(cells))
    return results


def long_recording(path, steps: int = 3000, recorded: int = 60):
    """A ``steps``-long recording: a real episode of ``recorded`` steps (DynamicOps, 64 x 64, a constant
    descending action) tiled in time."""
    import dataclasses

    import torch
    from tensordict import TensorDict

    from bvcf.data.recording import CameraImages, EpisodeRecorder, recording_name
    from bvcf.envs import ManiSkillTorchRLEnv
    from bvcf.rollout import run_episode

    class Descend:
        def reset(self, env_ids=None):
            pass

        def act(self, obs):
            b = obs.batch_size[0]
            action = torch.zeros(b, 7)
            action[:, 2] = -0.05
            return TensorDict(action=action, w_v=torch.rand(b), w_c=torch.rand(b), sigma_v=torch.rand(b),
                              sigma_c=torch.rand(b), attention=torch.rand(b, 4, 4, 4), batch_size=[b])

    env = ManiSkillTorchRLEnv("UR5eDynamicOps-v1", camera_size=64, seed=0)
    recorder = EpisodeRecorder(env, dict(method="bench", task="UR5eDynamicOps-v1", disturbance="moderate", seed=0))
    run_episode(env, Descend(), 0, recorder=recorder, should_stop=lambda: recorder.step >= recorded)
    short = recorder.finish()
    env.close()
    reps = -(-steps // recorded)
    tile = lambda a: np.concatenate([a] * reps)[:steps]  # noqa: E731
    images = {name: CameraImages(np.concatenate([c.steps + k * recorded for k in range(reps)]),
                                 tile(c.rgb), tile(c.depth)) for name, c in short.images.items()}
    for camera in images.values():
        keep = camera.steps < steps
        camera.steps, camera.rgb, camera.depth = camera.steps[keep], camera.rgb[keep], camera.depth[keep]
    long = dataclasses.replace(
        short, meta=dict(short.meta, steps=steps), qpos=tile(short.qpos), tcp=tile(short.tcp),
        ft_wrench=tile(short.ft_wrench), action=tile(short.action), trajectory_error=tile(short.trajectory_error),
        success=tile(short.success), events={k: tile(v) for k, v in short.events.items()},
        diagnostics={k: tile(v) for k, v in short.diagnostics.items()},
        objects=[dataclasses.replace(o, poses=tile(o.poses)) for o in short.objects], images=images)
    return long.save(path / "run" / "recordings" / recording_name("bench", "UR5eDynamicOps-v1", "moderate", 0))


def bench_web_open(steps: int = 3000, repeats: int = 3) -> dict[str, float]:
    import socket
    import tempfile
    from pathlib import Path

    import h5py
    import viser

    from bvcf.web.app import WebApp

    with tempfile.TemporaryDirectory() as folder:
        path = long_recording(Path(folder), steps)

        def read_arrays():
            def read(_, node):
                if isinstance(node, h5py.Dataset):
                    node[()]

            with h5py.File(path, "r") as f:
                f.visititems(read)

        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
        apps = []

        def open_app():
            apps.append(WebApp(server, Path(folder)))
            apps[-1].close()

        floor = median_seconds(read_arrays, repeats, warmup=1)
        seconds = median_seconds(open_app, repeats, warmup=0)
        server.stop()
        size = path.stat().st_size / 2**20
    print(f"web_open: a {steps}-step recording ({size:.1f} MiB) opens in {seconds:.2f} s; reading its arrays with "
          f"h5py alone {floor:.2f} s (x{seconds / floor:.1f}). Target: <= 3 s")
    return dict(open_s=seconds, read_s=floor)


@dataclass
class BenchConfig:
    only: Optional[Literal["capture", "env_steps", "policy", "methods", "closed_loop", "web_open"]] = None
    """run one section only"""
    resolution: int = 128
    repeats: int = 100
    steps: int = 200
    """env steps per measurement (env_steps)"""
    num_envs: int = 1
    sim_backend: str = "physx_cpu"


def main(cfg: BenchConfig) -> None:
    sections = {"capture": lambda: bench_capture(cfg.resolution, cfg.repeats),
                "env_steps": lambda: bench_env_steps(cfg.resolution, cfg.steps, cfg.num_envs, cfg.sim_backend),
                "policy": lambda: bench_policy(64, cfg.repeats),
                "methods": lambda: bench_methods(64),
                "closed_loop": lambda: bench_closed_loop(cfg.resolution, cfg.steps),
                "web_open": lambda: bench_web_open()}
    for name, run in sections.items():
        if cfg.only in (None, name):
            run()


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, BenchConfig)
