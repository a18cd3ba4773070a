"""Scripted grasp expert for UR5eGrasp-v1, from privileged object state.

Cartesian waypoints under the ``pd_ee_delta_pose`` controller: turn the jaws
across the object's narrow side while moving above it, descend, close, lift,
hold. Each step commands the remaining error, clipped to the controller's
range, so it is closed-loop and recovers from small pushes. All state is
batched over environments.
"""

from __future__ import annotations

import math

import torch

from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

from ..grasp import APPROACH_HEIGHT, GRASP_MIN_HEIGHT

LIFT = 0.12  # m above the grasp point
CLOSE_STEPS = 6
MAX_STEP = 0.025  # m per control step
# Each step commands this fraction of the remaining error. Below 1 so that the
# loop stays stable when actions reach the robot a control step or two late.
FEEDBACK_GAIN = 0.5


def _wrap_half_turn(angle: torch.Tensor) -> torch.Tensor:
    """Angle modulo pi into [-pi/2, pi/2): a parallel gripper is symmetric under a half turn."""
    return torch.remainder(angle + math.pi / 2, math.pi) - math.pi / 2


def gripper_yaw(tcp_quat: torch.Tensor) -> torch.Tensor:
    """Yaw of the jaws' closing axis (the TCP's y axis) about world z, 0 along world y."""
    y_axis = quaternion_to_matrix(tcp_quat)[..., :, 1]
    return torch.atan2(y_axis[..., 1], y_axis[..., 0]) - math.pi / 2


def object_yaw(obj_quat: torch.Tensor) -> torch.Tensor:
    x_axis = quaternion_to_matrix(obj_quat)[..., :, 0]
    return torch.atan2(x_axis[..., 1], x_axis[..., 0])


class GraspExpert:
    """Batched phase machine: 0 above, 1 descend, 2 close, 3 lift, 4 hold."""

    def __init__(self, env):
        self.env = env.unwrapped
        arm = self.env.agent.controller.controllers["arm"].config
        if self.env.agent.control_mode != "pd_ee_delta_pose":
            raise ValueError(f"GraspExpert drives pd_ee_delta_pose, the env uses {self.env.agent.control_mode!r}")
        self.pos_scale, self.rot_scale = float(arm.pos_upper), float(arm.rot_upper)
        n = self.env.num_envs
        self.phase = torch.zeros(n, dtype=torch.long, device=self.env.device)
        self.timer = torch.zeros(n, dtype=torch.long, device=self.env.device)
        self.lift_target = torch.zeros(n, 3, device=self.env.device)

    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        idx = slice(None) if env_idx is None else env_idx
        self.phase[idx] = 0
        self.timer[idx] = 0

    def act(self) -> torch.Tensor:
        env = self.env
        tcp, obj = env.agent.tcp_pose, env.obj.pose
        grasp_point = obj.p.clone()
        grasp_point[:, 2] = torch.clamp(obj.p[:, 2], min=GRASP_MIN_HEIGHT)
        target = grasp_point.clone()
        above = self.phase == 0
        target[above, 2] += APPROACH_HEIGHT
        lifting = self.phase >= 3
        target[lifting] = self.lift_target[lifting]
        closing = self.phase == 2
        target[closing] = tcp.p[closing]
        error = target - tcp.p
        yaw_error = _wrap_half_turn(object_yaw(obj.q) - gripper_yaw(tcp.q))
        yaw_error = torch.where(self.phase <= 1, yaw_error, torch.zeros_like(yaw_error))

        # phase transitions
        reached = torch.linalg.norm(error, dim=1) < 0.006
        aligned = yaw_error.abs() < 0.03
        self.timer += 1
        advance = ((self.phase == 0) & reached & aligned) | ((self.phase == 1) & reached) \
            | ((self.phase == 2) & (self.timer >= CLOSE_STEPS)) | ((self.phase == 3) & reached)
        self.phase = torch.where(advance, (self.phase + 1).clamp(max=4), self.phase)
        self.timer = torch.where(advance, torch.zeros_like(self.timer), self.timer)
        start_lift = advance & (self.phase == 3)
        self.lift_target[start_lift] = tcp.p[start_lift] + torch.tensor([0.0, 0.0, LIFT], device=env.device)

        step = (FEEDBACK_GAIN * error).clamp(-MAX_STEP, MAX_STEP)
        action = torch.zeros(env.num_envs, 7, device=env.device)
        action[:, :3] = step / self.pos_scale
        # the rotation command turns about the TCP's z axis, which points down
        action[:, 5] = (-FEEDBACK_GAIN * yaw_error / self.rot_scale).clamp(-1, 1)
        action[:, 6] = torch.where(self.phase >= 2, -1.0, 1.0)
        return action.clamp(-1, 1)
