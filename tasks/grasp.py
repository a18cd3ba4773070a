"""UR5eGrasp-v1: pick up one object of several shapes and sizes and hold it still in the air."""

from __future__ import annotations

import math
from typing import Any

import torch

from mani_skill.utils.registration import register_env

from .base import sample_planar_pose

# the scene's public names, importable from here as before
from .tabletop import (APPROACH_HEIGHT, GRASP_MIN_HEIGHT, OBJECT_DENSITY, OBJECTS, WORKSPACE_CENTER,  # noqa: F401
                       WORKSPACE_HALF, GraspObject, TabletopObjectEnv, build_grasp_object)

LIFT_HEIGHT = 0.05  # m above the resting height
HOLD_TIME = 0.5  # s the lifted object must stay still
STILL_LINEAR_SPEED = 0.02  # m/s
STILL_ANGULAR_SPEED = 0.5  # rad/s


@register_env("UR5eGrasp-v1", max_episode_steps=120)
class UR5eGraspEnv(TabletopObjectEnv):
    """**Task Description:** grasp the object on the table with the UR5e's
    parallel gripper, lift it and hold it still.

    **Randomizations:**
    - the object's shape: one of ``OBJECTS`` (boxes of three sizes, an upright
      cylinder, a sphere, a hexagonal prism and a lying capsule made with
      trimesh), drawn per environment at each reconfiguration (every episode
      when ``num_envs == 1``, as ManiSkill's PickSingleYCB-v1 does);
    - its position: uniform in ``WORKSPACE_CENTER +- WORKSPACE_HALF`` (x, y);
    - its yaw: uniform in [-pi, pi).
    ``gym.make(..., objects=("bar",), pose_scale=0.2)`` narrows both (a simpler
    setting for quick experiments and tests).

    **Success Conditions:** the object is at least ``LIFT_HEIGHT`` (5 cm)
    above its resting height, grasped by both pads, and still (linear speed
    < 2 cm/s, angular speed < 0.5 rad/s, both from its pose change over each
    control step) for ``HOLD_TIME`` (0.5 s) in a row.

    **Metrics in info:** ``lifted``, ``is_grasped`` and the common metrics of
    :class:`UR5eTableEnv`; ``peak_contact_force`` is the largest net contact
    force on a finger. Reference path: start, 10 cm above the grasp point, the
    grasp point, 10 cm above it again.
    """

    instruction = "pick up the object on the table and hold it still above the table"
    ends_holding = True
    """the episode ends with the grasped object held still where it was lifted to (policies may latch the hold)"""

    reference_waypoints = 3

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            half = tuple(self.pose_scale * h for h in WORKSPACE_HALF)
            xy, q = sample_planar_pose(self._batched_episode_rng[env_idx], b, WORKSPACE_CENTER, half,
                                       self.pose_scale * math.pi)
            xyz = self.place_object(env_idx, xy, q)
            self._last_obj_p[env_idx] = xyz
            self._last_obj_q[env_idx] = q
            self._still_steps[env_idx] = 0
            grasp_point = xyz.clone()
            grasp_point[:, 2] = grasp_point[:, 2].clamp(min=GRASP_MIN_HEIGHT)
            lift = torch.tensor([0.0, 0.0, APPROACH_HEIGHT])
            self.reference_path[env_idx, 1:] = torch.stack([grasp_point + lift, grasp_point, grasp_point + lift], 1)

    def _after_reconfigure(self, options: dict):
        super()._after_reconfigure(options)
        with torch.device(self.device):
            self._still_steps = torch.zeros(self.num_envs, dtype=torch.int32)
            self._last_obj_p = torch.zeros(self.num_envs, 3)
            self._last_obj_q = torch.zeros(self.num_envs, 4)

    @property
    def hold_steps(self) -> int:
        return int(math.ceil(HOLD_TIME * self.control_freq))

    def _evaluate_task(self, fresh: torch.Tensor) -> dict[str, Any]:
        grasped = self.agent.is_grasping(self.obj)
        # Speeds from the pose change over the control step: PhysX's reported
        # velocity of a body squeezed between the pads carries solver bias.
        pose = self.obj.pose
        lifted = pose.p[:, 2] >= self.object_half_heights + LIFT_HEIGHT
        linear = torch.linalg.norm(pose.p - self._last_obj_p, dim=1) / self.control_timestep
        turn = 2 * torch.acos(torch.abs((pose.q * self._last_obj_q).sum(1)).clamp(max=1.0))
        angular = turn / self.control_timestep
        self._last_obj_p = torch.where(fresh[:, None], pose.p, self._last_obj_p)
        self._last_obj_q = torch.where(fresh[:, None], pose.q, self._last_obj_q)
        still = (linear < STILL_LINEAR_SPEED) & (angular < STILL_ANGULAR_SPEED)
        holding = lifted & grasped & still
        counted = torch.where(holding, self._still_steps + 1, torch.zeros_like(self._still_steps))
        self._still_steps = torch.where(fresh, counted, self._still_steps)
        success = self._still_steps >= self.hold_steps
        return dict(success=success, lifted=lifted, is_grasped=grasped, obj_pose=pose.raw_pose)

    def _task_contact_force(self) -> torch.Tensor:
        return self.finger_contact_force()

    def _get_obs_extra(self, info: dict):
        obs = super()._get_obs_extra(info)
        if "state" in self.obs_mode:
            obj = self.pose_of(info, "obj_pose", self.obj)
            obs.update(obj_pose=obj, tcp_to_obj_pos=obj[:, :3] - self.pose_of(info, "tcp_pose", self.agent.tcp)[:, :3])
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        obj = self.pose_of(info, "obj_pose", self.obj)
        distance = torch.linalg.norm(obj[:, :3] - self.pose_of(info, "tcp_pose", self.agent.tcp)[:, :3], dim=1)
        reward = 1 - torch.tanh(5 * distance)
        reward = reward + info["is_grasped"].float()
        height = (obj[:, 2] - self.object_half_heights).clamp(0, LIFT_HEIGHT) / LIFT_HEIGHT
        reward = reward + info["is_grasped"].float() * height
        reward = reward + info["lifted"].float() * info["is_grasped"].float() * (self._still_steps.float() / self.hold_steps)
        reward[info["success"]] = 5.0
        return reward

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / 5.0
