"""The UR5e in its table scene: one RGB-D frame and a short controlled motion, saved to a run folder.

    python -m bvcf.first_run --run-dir runs/first_run

Writes ``rgbd.png`` (scene and wrist RGB above their depth), ``frames.npz``
(raw RGB uint8 and depth int16 mm with the camera intrinsics), ``motion.csv``
(commanded and reached TCP positions and the wrist wrench per control step),
``motion.png`` (the same, plotted) and ``summary.json``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from tqdm import tqdm

import bvcf  # noqa: F401  (registers the agent and tasks)
from bvcf.agents.ur5e import WRIST_CAMERA_UID
from bvcf.tasks.base import SCENE_CAMERA_UID


@dataclass
class FirstRunConfig:
    run_dir: Path = Path("runs/first_run")
    """folder the frame, motion log and plots go to"""
    resolution: int = 128
    """width and height of both cameras"""
    side: float = 0.10
    """edge of the square the TCP traces, m"""
    steps_per_side: int = 10
    seed: int = 0


def _depth_image(depth_mm: np.ndarray) -> np.ndarray:
    valid = depth_mm > 0
    scaled = np.zeros(depth_mm.shape, dtype=np.float32)
    if valid.any():
        lo, hi = np.percentile(depth_mm[valid], [1, 99])
        scaled = np.clip((depth_mm - lo) / max(hi - lo, 1.0), 0, 1)
    rgb = (plt.get_cmap("viridis")(scaled)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def square_waypoints(start: np.ndarray, side: float, steps_per_side: int) -> np.ndarray:
    """TCP positions around a horizontal square starting and ending at ``start``."""
    corners = start + np.array([[0, 0, 0], [side, 0, 0], [side, side, 0], [0, side, 0], [0, 0, 0]])
    legs = [np.linspace(a, b, steps_per_side + 1)[1:] for a, b in zip(corners[:-1], corners[1:])]
    return np.concatenate(legs)


def main(cfg: FirstRunConfig) -> dict:
    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    env = gym.make("UR5eTable-v1", obs_mode="rgbd", control_mode="pd_ee_target_delta_pose",
                   camera_width=cfg.resolution, camera_height=cfg.resolution)
    obs, _ = env.reset(seed=cfg.seed)
    agent = env.unwrapped.agent
    cams = (SCENE_CAMERA_UID, WRIST_CAMERA_UID)
    rgb = {c: obs["sensor_data"][c]["rgb"][0].cpu().numpy() for c in cams}
    depth = {c: obs["sensor_data"][c]["depth"][0, ..., 0].cpu().numpy() for c in cams}
    intrinsics = {c: obs["sensor_param"][c]["intrinsic_cv"][0].cpu().numpy() for c in cams}
    top = np.concatenate([rgb[c] for c in cams], axis=1)
    bottom = np.concatenate([_depth_image(depth[c]) for c in cams], axis=1)
    plt.imsave(cfg.run_dir / "rgbd.png", np.concatenate([top, bottom], axis=0))
    np.savez_compressed(cfg.run_dir / "frames.npz", **{f"{c}_rgb": rgb[c] for c in cams},
                        **{f"{c}_depth_mm": depth[c] for c in cams}, **{f"{c}_K": intrinsics[c] for c in cams})

    start = agent.tcp_pose.p[0].cpu().numpy()
    targets = square_waypoints(start, cfg.side, cfg.steps_per_side)
    pos_scale = agent.controller.controllers["arm"].config.pos_upper
    rows, previous = [], start
    for step, target in enumerate(tqdm(targets, desc="square motion", unit="step")):
        action = torch.zeros(1, 7)
        action[0, :3] = torch.as_tensor((target - previous) / pos_scale, dtype=torch.float32)
        action[0, 6] = 1.0 if step < len(targets) // 2 else -1.0  # close the gripper halfway
        obs, *_ = env.step(action)
        previous = target
        reached = agent.tcp_pose.p[0].cpu().numpy()
        wrench = obs["extra"]["ft_wrench"][0].cpu().numpy()
        rows.append([step, *target, *reached, float(np.linalg.norm(reached - target)) * 1e3, *wrench,
                     float(agent.gripper_opening()[0]) * 1e3])
    env.close()
    header = ["step", "target_x", "target_y", "target_z", "tcp_x", "tcp_y", "tcp_z", "error_mm",
              "fx", "fy", "fz", "tx", "ty", "tz", "gripper_opening_mm"]
    with open(cfg.run_dir / "motion.csv", "w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    log = np.array(rows)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    axes[0].plot(log[:, 1], log[:, 2], "k--", label="commanded")
    axes[0].plot(log[:, 4], log[:, 5], "C0-o", ms=3, label="reached")
    axes[0].set(xlabel="x (m)", ylabel="y (m)", title="TCP path", aspect="equal")
    axes[0].legend()
    axes[1].plot(log[:, 0], log[:, 7])
    axes[1].set(xlabel="control step", ylabel="mm", title="tracking error")
    for i, name in enumerate(["fx", "fy", "fz"]):
        axes[2].plot(log[:, 0], log[:, 8 + i], label=name)
    axes[2].set(xlabel="control step", ylabel="N", title="wrist force (flange frame)")
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(cfg.run_dir / "motion.png", dpi=110)
    plt.close(fig)
    summary = dict(
        run_dir=str(cfg.run_dir), resolution=cfg.resolution, steps=len(rows),
        mean_tracking_error_mm=float(log[:, 7].mean()), final_tracking_error_mm=float(log[-1, 7]),
        max_wrench_force_n=float(np.linalg.norm(log[:, 8:11], axis=1).max()),
        wrist_depth_valid_fraction=float((depth[WRIST_CAMERA_UID] > 0).mean()),
    )
    (cfg.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    print(f"wrote {cfg.run_dir}/rgbd.png, frames.npz, motion.csv, motion.png, summary.json")
    return summary


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, FirstRunConfig)
