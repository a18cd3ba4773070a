"""UR5eDynamicOps-v1: move one object through a sequence of goal spots while the scene is disturbed."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import sapien
import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from .tabletop import APPROACH_HEIGHT, GRASP_MIN_HEIGHT, OBJECTS, WORKSPACE_CENTER, WORKSPACE_HALF, TabletopObjectEnv

NUM_SUBGOALS = 3
PLACE_TOLERANCE = 0.025  # m, horizontal distance of the object's centre to the goal
RESTING_TOLERANCE = 0.008  # m above its resting height
MIN_SPOT_SEPARATION = 0.08  # m between the start and goal spots
GOAL_MARKER_RADIUS = 0.03
# shapes that stay where they are put (no spheres or lying capsules)
DYNAMIC_OPS_OBJECTS = tuple(o for o in OBJECTS if o.name in ("cube_small", "cube_large", "bar", "cylinder", "hex_prism"))


@register_env("UR5eDynamicOps-v1", max_episode_steps=400)
class UR5eDynamicOpsEnv(TabletopObjectEnv):
    """**Task Description:** a continuous operation of ``NUM_SUBGOALS`` (3)
    pick-and-place sub-goals in one episode: pick the object up and put it
    down on the lit goal spot; when it rests there, released, the next spot
    lights up; move it on from each spot to the next. The disturbance preset
    is ``moderate`` by default: the lighting changes within the episode, an
    occluder sweeps across the scene camera's view in some episodes, pushes
    hit the object and the arm, actions arrive a control step late and every
    sensor is noisy (see :mod:`bvcf.tasks.disturbances`).

    **Randomizations:**
    - the object's shape: one of ``DYNAMIC_OPS_OBJECTS`` (boxes, an upright
      cylinder, a hexagonal prism), per reconfiguration as in UR5eGrasp-v1;
    - its start position and the goal spots: uniform in the grasp task's
      workspace, each at least ``MIN_SPOT_SEPARATION`` (8 cm) from the
      others; the object's yaw uniform in [-pi, pi);
    - the disturbances, from the episode seed.

    **Success Conditions:** all sub-goals done within the time limit (400
    control steps, 20 s). Sub-goal k is done when the object's centre is within
    ``PLACE_TOLERANCE`` (2.5 cm) of spot k horizontally, the object rests on
    the table (within 8 mm of its resting height) and the gripper no longer
    holds it.

    **Metrics in info:** ``subgoals_done`` (0-3), ``is_grasped`` and the
    common metrics of :class:`UR5eTableEnv`; ``peak_contact_force`` is the
    largest net contact force on a finger. Reference path: start, then for
    the start spot and each goal spot in turn: 10 cm above it, at it, 10 cm
    above it.
    """

    instruction = "pick up the object and place it on the marked spot, three times in a row"

    object_pool = DYNAMIC_OPS_OBJECTS
    default_disturbance = "moderate"
    reference_waypoints = 3 * (NUM_SUBGOALS + 1)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        builder = self.scene.create_actor_builder()
        builder.add_cylinder_visual(radius=GOAL_MARKER_RADIUS, half_length=0.001,
                                    pose=sapien.Pose(q=[math.cos(math.pi / 4), 0, -math.sin(math.pi / 4), 0]),
                                    material=sapien.render.RenderMaterial(base_color=[0.1, 0.85, 0.2, 1]))
        builder.initial_pose = sapien.Pose(p=[0, 0, 0.001])
        self.goal_marker = builder.build_kinematic(name="goal_marker")

    def _after_reconfigure(self, options: dict):
        super()._after_reconfigure(options)
        with torch.device(self.device):
            self.goal_spots = torch.zeros(self.num_envs, NUM_SUBGOALS, 2)
            self.subgoals_done = torch.zeros(self.num_envs, dtype=torch.long)

    def _draw_spots(self, rng, count: int) -> torch.Tensor:
        """(count, 2) spots at least MIN_SPOT_SEPARATION apart, by rejection from one env's rng."""
        spots: list[np.ndarray] = []
        while len(spots) < count:
            spot = np.array(WORKSPACE_CENTER) + rng.uniform(-1.0, 1.0, size=2) * np.array(WORKSPACE_HALF)
            if all(np.linalg.norm(spot - s) >= MIN_SPOT_SEPARATION for s in spots):
                spots.append(spot)
        return torch.as_tensor(np.stack(spots), dtype=torch.float32)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            spots = torch.stack([self._draw_spots(self._batched_episode_rng[int(i)], NUM_SUBGOALS + 1)
                                 for i in env_idx.tolist()]).to(self.device)  # (b, 4, 2)
            yaw = torch.as_tensor(self._batched_episode_rng[env_idx].uniform(-math.pi, math.pi),
                                  dtype=torch.float32).reshape(b)
            zero = torch.zeros(b)
            self.place_object(env_idx, spots[:, 0], torch.stack([torch.cos(yaw / 2), zero, zero, torch.sin(yaw / 2)], 1))
            half = self.object_half_heights[env_idx]
            self.goal_spots[env_idx] = spots[:, 1:]
            self.subgoals_done[env_idx] = 0
            grasp_z = half.clamp(min=GRASP_MIN_HEIGHT)
            points = torch.cat([spots, grasp_z[:, None, None].expand(b, NUM_SUBGOALS + 1, 1)], 2)
            up = torch.tensor([0.0, 0.0, APPROACH_HEIGHT])
            self.reference_path[env_idx, 1:] = torch.stack([points + up, points, points + up], 2).flatten(1, 2)
            self._place_marker()

    @property
    def goal_position(self) -> torch.Tensor:
        """(N, 3) where the object's centre goes for the current sub-goal (the last one once all are done)."""
        k = self.subgoals_done.clamp(max=NUM_SUBGOALS - 1)
        xy = self.goal_spots[torch.arange(self.num_envs, device=self.device), k]
        return torch.cat([xy, self.object_half_heights[:, None]], 1)

    def _place_marker(self):
        p = self.goal_position.clone()
        p[:, 2] = 0.001
        self.goal_marker.set_pose(Pose.create_from_pq(p=p))

    def _evaluate_task(self, fresh: torch.Tensor) -> dict[str, Any]:
        grasped = self.agent.is_grasping(self.obj)
        pose = self.obj.pose
        near = torch.linalg.norm(pose.p[:, :2] - self.goal_position[:, :2], dim=1) <= PLACE_TOLERANCE
        resting = pose.p[:, 2] <= self.object_half_heights + RESTING_TOLERANCE
        done_now = fresh & near & resting & ~grasped & (self.subgoals_done < NUM_SUBGOALS)
        if bool(done_now.any()):
            self.subgoals_done = self.subgoals_done + done_now.long()
            self._place_marker()
        return dict(success=self.subgoals_done >= NUM_SUBGOALS, subgoals_done=self.subgoals_done.clone(),
                    is_grasped=grasped, obj_pose=pose.raw_pose)

    def _task_contact_force(self) -> torch.Tensor:
        return self.finger_contact_force()

    def _get_obs_extra(self, info: dict):
        obs = super()._get_obs_extra(info)
        obs.update(goal_pos=self.goal_position, subgoals_done=self.subgoals_done[:, None].float())
        if "state" in self.obs_mode:
            obj = self.pose_of(info, "obj_pose", self.obj)
            obs.update(obj_pose=obj, tcp_to_obj_pos=obj[:, :3] - self.pose_of(info, "tcp_pose", self.agent.tcp)[:, :3],
                       obj_to_goal_pos=self.goal_position - obj[:, :3])
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        grasped = info["is_grasped"].float()
        obj = self.pose_of(info, "obj_pose", self.obj)[:, :3]
        reach = 1 - torch.tanh(5 * torch.linalg.norm(obj - self.pose_of(info, "tcp_pose", self.agent.tcp)[:, :3], dim=1))
        to_goal = 1 - torch.tanh(5 * torch.linalg.norm(obj[:, :2] - self.goal_position[:, :2], dim=1))
        # within a sub-goal: reach the object, hold it, bring it to the spot, let go there
        stage = reach + grasped + (grasped + (1 - grasped) * reach) * to_goal
        reward = 3.0 * info["subgoals_done"].float() + stage.clamp(max=3.0)
        reward[info["success"]] = 3.0 * NUM_SUBGOALS + 1
        return reward

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / (3.0 * NUM_SUBGOALS + 1)
