"""External forces: pushes on the object (a velocity kick) or on the arm's wrist (a force for
``PUSH_DURATION_S``, as joint torques J^T F), starting as a Poisson process."""

from __future__ import annotations

import math
from typing import Optional

import torch

from bvcf.agents.ur5e.kinematics import position_jacobian

from .config import DisturbanceConfig

PUSH_DURATION_S = 0.2


class Pushes:
    def __init__(self, config: DisturbanceConfig, num_envs: int):
        self.config = config
        self.num_envs = n = num_envs
        self.steps_left = torch.zeros(n, dtype=torch.long)
        self.force = torch.zeros(n, 3, dtype=torch.float64)
        self.arm_torque: Optional[torch.Tensor] = None
        self.object_kicked = torch.zeros(n, dtype=torch.bool)
        """per env: an object velocity kick began in the last control step"""
        self.arm_pushed = torch.zeros(n, dtype=torch.bool)
        """per env: a wrist force acted in the last control step"""

    def reset(self, env_idx: torch.Tensor) -> None:
        self.steps_left[env_idx] = 0
        if self.arm_torque is not None:
            self.arm_torque[env_idx] = 0

    def before_control_step(self, env, generators: list[torch.Generator]) -> None:
        """Start pushes (one draw per env from its generator) and set the arm torques of this control step."""
        c = self.config
        self.object_kicked = torch.zeros(self.num_envs, dtype=torch.bool)
        self.arm_pushed = self.steps_left > 0
        if c.push_rate_hz <= 0 or (c.push_force_n <= 0 and c.push_object_speed <= 0):
            return
        probability = 1 - math.exp(-c.push_rate_hz * env.control_timestep)
        objects = getattr(env, "disturbed_object", None)
        kicks = torch.zeros(self.num_envs, 3)
        # the tests on plain numbers: this runs every control step, and a push starts in about 1 step in 70
        busy = self.steps_left.tolist()
        for i in range(self.num_envs):
            u = torch.rand(3, generator=generators[i], dtype=torch.float64)
            start, _, on_object_draw = u.tolist()
            if busy[i] > 0 or start >= probability:
                continue
            heading = 2 * math.pi * u[1]
            direction = torch.stack([torch.cos(heading), torch.sin(heading), torch.zeros_like(heading)])
            on_object = objects is not None and (c.push_force_n <= 0 or (c.push_object_speed > 0 and on_object_draw < 0.5))
            if on_object:
                kicks[i] = (direction * c.push_object_speed).float()
            else:
                self.force[i] = direction * c.push_force_n
                self.steps_left[i] = max(1, round(PUSH_DURATION_S / env.control_timestep))
        kicked = (kicks != 0).any(1)
        if objects is not None and bool(kicked.any()):
            objects.set_linear_velocity(objects.get_linear_velocity() + kicks.to(env.device))
        pushing = self.steps_left > 0
        self.object_kicked = kicked
        self.arm_pushed = pushing.clone()
        if self.arm_torque is None and not bool(pushing.any()):
            return
        qpos = env.agent.robot.get_qpos()[:, :6].double().cpu()
        forces = torch.where(pushing[:, None], self.force, torch.zeros_like(self.force))
        self.arm_torque = torch.einsum("nij,ni->nj", position_jacobian(qpos), forces)
        self.steps_left = (self.steps_left - 1).clamp(min=0)
        if env.gpu_sim_enabled:
            env.scene._gpu_apply_all()  # the object's new velocity, before the controller's own GPU writes

    def before_simulation_step(self, env) -> None:
        if self.arm_torque is None:
            return
        qf = torch.zeros(self.num_envs, env.agent.robot.max_dof, device=env.device)
        qf[:, :6] = self.arm_torque.float().to(env.device)
        env.agent.robot.set_qf(qf)
        if env.gpu_sim_enabled:
            env.scene.px.gpu_apply_articulation_qf()
        if not bool(self.arm_torque.any()):
            self.arm_torque = None
