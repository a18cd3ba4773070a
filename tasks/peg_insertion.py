"""UR5ePegInsertion-v1: insert a square peg, held in the gripper, into a hole with 2 mm clearance."""

from __future__ import annotations

import math
from typing import Any

import sapien
import torch

from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from .base import UR5eTableEnv, sample_planar_pose
from .tabletop import OBJECT_DENSITY

PEG_HALF_WIDTH = 0.0125  # m, a 25 mm square peg
PEG_HALF_LENGTH = 0.045  # m, 90 mm long
CLEARANCE = 0.002  # m, hole width minus peg width (1 mm a side)
HOLE_HALF_WIDTH = PEG_HALF_WIDTH + CLEARANCE / 2
HOLE_DEPTH = 0.04  # m
FIXTURE_HALF_WIDTH = 0.05  # m, outer half size of the block with the hole
INSERT_DEPTH = 0.025  # m the peg's tip must be below the hole's rim for success
GRIP_FROM_TOP = 0.0125  # m from the peg's top face to the TCP (the pads' centre)
GRIP_OFFSET_RANGE = 0.004  # m, random slip of the peg along its axis at reset
HOLE_REGION_CENTER = (-0.1, 0.0)
HOLE_REGION_HALF = (0.08, 0.12)
HOLE_YAW_RANGE = math.pi / 4  # a square hole repeats every quarter turn
APPROACH_CLEARANCE = 0.03  # m above the rim, the reference path's pre-insertion point
HELD_RADIUS = 0.06  # m from the TCP to the peg's centre within which the peg is in the hand


@register_env("UR5ePegInsertion-v1", max_episode_steps=150)
class UR5ePegInsertionEnv(UR5eTableEnv):
    """**Task Description:** the UR5e holds a 25 mm square peg upright in its
    gripper and must insert it into the square hole of a block on the table.
    The hole is 27 mm wide (``CLEARANCE`` = 2 mm, 1 mm a side) and 40 mm deep.

    **Randomizations:**
    - the block's position: uniform in ``HOLE_REGION_CENTER +- HOLE_REGION_HALF`` (x, y);
    - its yaw: uniform in [-pi/4, pi/4) (the hole repeats every quarter turn);
    - where the gripper holds the peg: its top face ``GRIP_FROM_TOP`` +- 4 mm
      above the pads' centre.

    **Success Conditions:** the peg's tip is at least ``INSERT_DEPTH`` (25 mm)
    below the hole's rim, and the peg's axis is inside the hole (within the
    clearance plus 1 mm of the hole's axis).

    **Metrics in info:** ``insertion_depth`` (m of the tip below the rim,
    negative above it), ``alignment_error`` (m, horizontal distance of the
    peg's tip from the hole's axis), ``is_grasped`` and the common metrics of
    :class:`UR5eTableEnv`; ``peak_contact_force`` is the largest contact force
    between the peg and the block. Reference path: start, ``APPROACH_CLEARANCE``
    above the hole, fully inserted (each the TCP position that puts the peg's
    tip there, given where the peg is held).
    """

    instruction = "insert the square peg into the hole of the block"

    reference_waypoints = 2
    visual_target_actor = "hole_fixture"
    visual_target_attribute = "fixture"
    visual_yaw_actors = ("hole_fixture", "peg")
    visual_yaw_period = math.pi / 2  # the square peg fits the hole at every quarter turn
    visual_held_actor = "peg"  # its tip must meet the hole's axis within 1 mm; the peg tilts in the jaws by ~2 mm

    @staticmethod
    def held_point(pose: torch.Tensor) -> torch.Tensor:
        """(N, 3) centre of the peg's lower face (its tip), from its (N, 7) pose."""
        axis = quaternion_to_matrix(pose[:, 3:7])[:, :3, 2]
        return pose[:, :3] - PEG_HALF_LENGTH * axis
    hold_gripper = -1.0  # the peg starts in the closed gripper

    def __init__(self, *args, reconfiguration_freq=None, num_envs: int = 1, **kwargs):
        # The peg starts pressed between the pads, and how PhysX resolves that contact in the first steps
        # depends on internal state that outlives a reset and is not in the env state: in a scene kept from
        # the episode before, the same seed and actions gave another episode. A scene rebuilt at every reset
        # (one env; batched envs reset in place) makes a seed fix its episode, as the tabletop tasks'
        # per-episode object does for them.
        if reconfiguration_freq is None:
            reconfiguration_freq = 1 if num_envs == 1 else 0
        super().__init__(*args, reconfiguration_freq=reconfiguration_freq, num_envs=num_envs, **kwargs)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.fixture = self._build_fixture()
        builder = self.scene.create_actor_builder()
        half = [PEG_HALF_WIDTH, PEG_HALF_WIDTH, PEG_HALF_LENGTH]
        builder.add_box_collision(half_size=half, density=OBJECT_DENSITY)
        builder.add_box_visual(half_size=half, material=sapien.render.RenderMaterial(base_color=[0.9, 0.55, 0.15, 1]))
        builder.initial_pose = sapien.Pose(p=[0, 0, 0.3])
        self.peg = builder.build(name="peg")
        self.disturbed_object = self.peg

    def _build_fixture(self):
        builder = self.scene.create_actor_builder()
        material = sapien.render.RenderMaterial(base_color=[0.25, 0.3, 0.4, 1])
        wall = (FIXTURE_HALF_WIDTH - HOLE_HALF_WIDTH) / 2
        centre = HOLE_HALF_WIDTH + wall
        z = HOLE_DEPTH / 2
        walls = [((centre, 0, z), (wall, FIXTURE_HALF_WIDTH, z)), ((-centre, 0, z), (wall, FIXTURE_HALF_WIDTH, z)),
                 ((0, centre, z), (HOLE_HALF_WIDTH, wall, z)), ((0, -centre, z), (HOLE_HALF_WIDTH, wall, z))]
        for position, half in walls:
            builder.add_box_collision(pose=sapien.Pose(p=list(position)), half_size=list(half))
            builder.add_box_visual(pose=sapien.Pose(p=list(position)), half_size=list(half), material=material)
        builder.initial_pose = sapien.Pose()
        return builder.build_kinematic(name="hole_fixture")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            rng = self._batched_episode_rng[env_idx]
            xy, q = sample_planar_pose(rng, b, HOLE_REGION_CENTER, HOLE_REGION_HALF, HOLE_YAW_RANGE)
            slip = torch.as_tensor(rng.uniform(-GRIP_OFFSET_RANGE, GRIP_OFFSET_RANGE), dtype=torch.float32).reshape(b)
            self.fixture.set_pose(Pose.create_from_pq(p=torch.cat([xy, torch.zeros(b, 1)], 1), q=q))

            # the peg upright between the closed pads, its faces along the jaws
            tcp = self.agent.tcp_pose
            tcp_p, tcp_q = tcp.p[env_idx], tcp.q[env_idx]
            tip_below_tcp = 2 * PEG_HALF_LENGTH - GRIP_FROM_TOP + slip
            peg_p = tcp_p.clone()
            peg_p[:, 2] -= tip_below_tcp - PEG_HALF_LENGTH
            self.peg.set_pose(Pose.create_from_pq(p=peg_p, q=_upright_yaw_of(tcp_q)))
            qpos = self.agent.robot.get_qpos()[env_idx].clone()
            qpos[:, 6:8] = PEG_HALF_WIDTH
            self.agent.robot.set_qpos(qpos)

            above = torch.cat([xy, (HOLE_DEPTH + APPROACH_CLEARANCE + tip_below_tcp)[:, None]], 1)
            inserted = torch.cat([xy, (HOLE_DEPTH - INSERT_DEPTH + tip_below_tcp)[:, None]], 1)
            self.reference_path[env_idx, 1:] = torch.stack([above, inserted], 1)

    def peg_tip(self) -> torch.Tensor:
        """(N, 3) centre of the peg's lower face."""
        return self.held_point(self.peg.pose.raw_pose)

    def _evaluate_task(self, fresh: torch.Tensor) -> dict[str, Any]:
        peg, hole = self.peg.pose.raw_pose, self.fixture.pose.raw_pose
        tip = self.held_point(peg)
        depth = HOLE_DEPTH - tip[:, 2]
        alignment = torch.linalg.norm(tip[:, :2] - hole[:, :2], dim=1)
        inside = alignment <= CLEARANCE + 0.001
        success = (depth >= INSERT_DEPTH) & inside
        return dict(success=success, insertion_depth=depth, alignment_error=alignment,
                    is_grasped=self.agent.is_grasping(self.peg), peg_pose=peg, hole_pose=hole)

    def _task_contact_force(self) -> torch.Tensor:
        return torch.linalg.norm(self.scene.get_pairwise_contact_forces(self.peg, self.fixture), dim=1)

    def can_still_succeed(self) -> torch.Tensor:
        """The peg is still in the hand: its centre within ``HELD_RADIUS`` of the TCP (a held peg's is 2-3 cm
        below it, less where it has slipped up the jaws). A dropped peg is never picked up again."""
        return torch.linalg.norm(self.peg.pose.p - self.agent.tcp_pose.p, dim=1) < HELD_RADIUS

    def _get_obs_extra(self, info: dict):
        obs = super()._get_obs_extra(info)
        hole = self.pose_of(info, "hole_pose", self.fixture)
        obs.update(hole_pose=hole)
        if "state" in self.obs_mode:
            peg = self.pose_of(info, "peg_pose", self.peg)
            obs.update(peg_pose=peg, tip_to_hole=hole[:, :3] - self.held_point(peg)
                       + torch.tensor([0.0, 0.0, HOLE_DEPTH], device=self.device))
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        align = 1 - torch.tanh(20 * info["alignment_error"])
        height_to_rim = (-info["insertion_depth"]).clamp(min=0)
        approach = 1 - torch.tanh(10 * height_to_rim)
        reward = info["is_grasped"].float() + align + align * approach
        inserted = (info["insertion_depth"].clamp(0, INSERT_DEPTH) / INSERT_DEPTH) * (info["alignment_error"] < CLEARANCE + 0.001)
        reward = reward + 2 * inserted.float()
        reward[info["success"]] = 6.0
        return reward

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / 6.0


def _upright_yaw_of(quat: torch.Tensor) -> torch.Tensor:
    """wxyz quaternion of a z-up frame with the yaw of the given (z-down TCP) frame's x axis."""
    w, x, y, z = quat.unbind(-1)
    x_axis = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)], -1)
    yaw = torch.atan2(x_axis[:, 1], x_axis[:, 0])
    zero = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), zero, zero, torch.sin(yaw / 2)], -1)
