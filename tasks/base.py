"""The table scene every UR5e task shares: table, floor, lights, cameras, F/T observation.

Frames: the table top is the plane z = 0, its centre the world origin; the
UR5e base stands on the table at ``ROBOT_BASE_XYZ`` looking along +x.
"""

from __future__ import annotations

import contextlib
import types
from typing import Any, Optional, Union

import numpy as np
import sapien
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common, sapien_utils
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_axis_angle
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from bvcf.agents.ur5e import FTSensorConfig, UR5e

from .disturbances import FIELD_NAMES, ActionDelay, DisturbanceConfig, DisturbanceDriver, resolve_disturbance

ROBOT_BASE_XYZ = (-0.55, 0.0, 0.0)
TABLE_SIZE = (1.6, 1.2, 0.05)  # m, top at z = 0
TABLE_HEIGHT = 0.75
SCENE_CAMERA_UID = "scene_camera"
SCENE_CAMERA_EYE = (0.35, 0.7, 0.75)
SCENE_CAMERA_TARGET = (-0.4, 0.0, 0.2)
SCENE_CAMERA_FOVY = np.deg2rad(58.0)


FULL_COLLECTION_EVERY = 25
"""scene rebuilds (reconfigurations) on the CPU sim per full garbage collection (see UR5eTableEnv._clear)"""


@contextlib.contextmanager
def _without_full_collection():
    """ManiSkill's module-level gc.collect() is a no-op inside (the generational collector still runs)."""
    import mani_skill.envs.sapien_env as sapien_env

    real = sapien_env.gc
    sapien_env.gc = types.SimpleNamespace(collect=lambda *args, **kwargs: 0)
    try:
        yield
    finally:
        sapien_env.gc = real


class UR5eTableEnv(BaseEnv):
    """Base of our tasks: a UR5e on a table with a wrist and a scene RGB-D camera.

    Keyword args beyond ManiSkill's:
        camera_width, camera_height: resolution of both cameras (default 128 x 128).
        disturbance: a preset of :mod:`bvcf.tasks.disturbances` (``none``,
            ``moderate``, ``strong``) or a :class:`DisturbanceConfig`; any of its
            fields may be passed too and overrides the preset.
        ft_sensor: :class:`FTSensorConfig` of the wrist force/torque sensor;
            by default its noise comes from the disturbance config.
        scene_camera: False leaves the fixed scene camera out (one camera
            rendered per step, the wrist camera's; default True).

    Extra observations: ``tcp_pose`` (7, position + wxyz quaternion, world
    frame) and ``ft_wrench`` (6, flange frame, see :mod:`bvcf.agents.ur5e.ft_sensor`).

    Metrics every task reports in ``info`` (tasks add their own):

    - ``success`` (bool).
    - ``completion_time``: s from reset to the first step with success, ``nan`` before.
    - ``path_deviation``: mm, the mean over the
      control steps so far of the distance from the TCP position to the
      episode's *reference path*, the polyline through the task's waypoints
      computed at reset from the seed's initial state (start TCP position,
      then each waypoint a scripted expert heads for; each task lists its
      waypoints). It measures how directly a policy moves, not whether it
      gets anywhere: a policy that stands still scores 0 on it. The
      evaluation's tables therefore report the *trajectory error* of
      :func:`time_aligned_error` (time-aligned to the privileged expert's own
      trajectory on the same seed), with this path deviation beside it.
    - ``peak_contact_force``: N, the largest task contact force so far (each
      task says which contact).

    The robustness score the evaluation reports is defined over these: for a
    policy and a set of seeds, ``robustness = success rate under the strong
    preset / success rate under none`` (see :mod:`bvcf.tasks.disturbances`).
    """

    instruction = "move the gripper over the table"
    """the task in one natural-language sentence (for language-conditioned policies)"""
    reference_waypoints = 1
    """number of points of the reference path after the start point"""
    visual_target_actor: Optional[str] = None
    """name of the actor whose position is the task's target state for vision (recorded in env_states)"""
    visual_yaw_actors: Optional[tuple[str, str]] = None
    """(target, held) actors whose yaw difference about the vertical, modulo ``visual_yaw_period``, the held one
    must be turned by (recorded in env_states); None where the task asks for no turn"""
    visual_yaw_period: float = 0.0
    hold_lift: float = 0.0
    """m the task scaffold's hold (:mod:`bvcf.tasks.scaffold`) rises above the point where the gripper closed"""
    visual_held_actor: Optional[str] = None
    """the held actor whose working point (:meth:`held_point`) must meet the target within millimetres: the task
    scaffold's ``target_position`` label is then the TCP position that puts it there; None where the TCP itself
    is what meets the target"""

    @staticmethod
    def held_point(pose: torch.Tensor) -> torch.Tensor:
        """(N, 3) the working point of ``visual_held_actor`` from its (N, 7) pose (position, wxyz)."""
        return pose[:, :3]

    SUPPORTED_ROBOTS = ["ur5e"]
    SUPPORTED_REWARD_MODES = ["normalized_dense", "dense", "sparse", "none"]
    agent: UR5e

    default_disturbance = "none"
    occlusion_line_of_sight = (SCENE_CAMERA_EYE, (-0.1, 0.0, 0.03))
    """(eye, target) the occluder crosses: the scene camera's view of the workspace centre"""
    disturbed_object = None
    """the Actor that object pushes act on; tasks with an object set it"""

    def __init__(self, *args, robot_uids: Union[str, type] = "ur5e", camera_width: int = 128,
                 camera_height: int = 128, disturbance: Union[str, DisturbanceConfig, None] = None,
                 ft_sensor: Optional[FTSensorConfig] = None, scene_camera: bool = True, **kwargs):
        if robot_uids not in self.SUPPORTED_ROBOTS and robot_uids is not UR5e:
            raise ValueError(f"unknown robot uid {robot_uids!r} for {type(self).__name__}; "
                             f"valid: {', '.join(self.SUPPORTED_ROBOTS)}")
        for name, value in (("camera_width", camera_width), ("camera_height", camera_height)):
            if not isinstance(value, int) or not 8 <= value <= 4096:
                raise ValueError(f"{name} must be an integer in [8, 4096], got {value!r}")
        self.camera_width, self.camera_height = camera_width, camera_height
        self.scene_camera = bool(scene_camera)
        self._rebuilds = 0  # scene rebuilds so far (see _clear)
        overrides = {k: kwargs.pop(k) for k in list(kwargs) if k in FIELD_NAMES}
        self.disturbance = resolve_disturbance(disturbance or self.default_disturbance, **overrides)
        self.ft_sensor_config = ft_sensor or FTSensorConfig(force_noise_std=self.disturbance.ft_force_noise_std,
                                                            torque_noise_std=self.disturbance.ft_torque_noise_std)
        self.action_delay = ActionDelay(self.disturbance.action_delay_steps)
        self.disturbances = DisturbanceDriver(self.disturbance, kwargs.get("num_envs", 1))
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # scene ------------------------------------------------------------------
    @property
    def _default_sensor_configs(self):
        """The fixed scene camera; none with ``scene_camera=False`` (a policy that reads the wrist camera alone
        then renders one camera per step, not two)."""
        if not self.scene_camera:
            return []
        pose = sapien_utils.look_at(SCENE_CAMERA_EYE, SCENE_CAMERA_TARGET)
        return [CameraConfig(SCENE_CAMERA_UID, pose, self.camera_width, self.camera_height,
                             SCENE_CAMERA_FOVY, 0.01, 4.0)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.9, 0.9, 0.8], [-0.2, 0.0, 0.1])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 10.0)

    def _load_agent(self, options: dict, initial_agent_poses=None, build_separate: bool = False):
        super()._load_agent(options, sapien.Pose(p=list(ROBOT_BASE_XYZ)), build_separate)
        # read by the agent's sensor configs, which ManiSkill parses after loading the agent
        self.agent.wrist_camera_width, self.agent.wrist_camera_height = self.camera_width, self.camera_height
        self.agent.configure_ft_sensor(self.ft_sensor_config)

    def _clear(self):
        # ManiSkill's _clear ends in a full gc.collect(), there to release GPU memory. On the CPU sim a full
        # collection walks every object the process holds (torch, the policy, ...): 0.1-0.8 s, most of a reset
        # that rebuilds the scene for the next episode's object. It runs every FULL_COLLECTION_EVERY rebuilds
        # there, so at most that many dropped scenes wait for the collector.
        self._rebuilds += 1
        if self.device.type != "cpu" or self._rebuilds % FULL_COLLECTION_EVERY == 0:
            return super()._clear()
        with _without_full_collection():
            super()._clear()

    def _load_scene(self, options: dict):
        self.table = self._build_static_box("table", TABLE_SIZE, (0, 0, -TABLE_SIZE[2] / 2), (0.62, 0.55, 0.46))
        self.floor = self._build_static_box("floor", (6.0, 6.0, 0.02), (0, 0, -TABLE_HEIGHT - 0.01), (0.32, 0.33, 0.36))
        self.disturbances.build_occluder(self.scene)

    def _build_static_box(self, name, size, center, rgb):
        builder = self.scene.create_actor_builder()
        half = [s / 2 for s in size]
        builder.add_box_collision(half_size=half)
        builder.add_box_visual(half_size=half, material=sapien.render.RenderMaterial(base_color=[*rgb, 1.0]))
        builder.initial_pose = sapien.Pose(p=list(center))
        return builder.build_static(name=name)

    def _load_lighting(self, options: dict):
        self.scene.set_ambient_light([0.35, 0.35, 0.35])
        self.scene.add_directional_light([0.3, 0.5, -1.0], [0.9, 0.9, 0.9], shadow=self.enable_shadow)
        self.disturbances.attach_lights(self.scene)

    def _after_reconfigure(self, options: dict):
        super()._after_reconfigure(options)
        self.disturbances.capture_cameras(self.scene.sensors)
        with torch.device(self.device):
            n = self.num_envs
            self.reference_path = torch.zeros(n, self.reference_waypoints + 1, 3)
            self._path_error_sum = torch.zeros(n)
            self._path_steps = torch.zeros(n)
            self._peak_force = torch.zeros(n)
            self._completion_time = torch.full((n,), float("nan"))
            self._evaluated_step = torch.full((n,), -1, dtype=torch.int32)

    # episode ------------------------------------------------------------------
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        qpos = torch.as_tensor(self.agent.keyframes["ready"].qpos, dtype=torch.float32, device=self.device)
        self.agent.reset(qpos.expand(len(env_idx), -1))
        self.agent.robot.set_pose(Pose.create_from_pq(torch.tensor(ROBOT_BASE_XYZ, device=self.device)))
        self.agent.ft_sensor.reset(env_idx)
        self.disturbances.reset(self, env_idx)
        self.action_delay.reset(env_idx, self.hold_action())
        self.reference_path[env_idx] = self.agent.tcp_pose.p[env_idx, None, :]
        self._path_error_sum[env_idx] = 0
        self._path_steps[env_idx] = 0
        self._peak_force[env_idx] = 0
        self._completion_time[env_idx] = float("nan")
        self._evaluated_step[env_idx] = -1

    hold_gripper = 1.0
    """gripper command of ``hold_action``: +1 open, -1 closed"""

    def hold_action(self) -> torch.Tensor:
        """(N, A) action that keeps the arm where it is and the gripper as the task starts it."""
        hold = torch.zeros(self.num_envs, self.agent.action_space.shape[-1], device=self.device)
        mode = self.agent.control_mode
        if mode == "pd_joint_pos":
            hold[:, :6] = self.agent.robot.get_qpos()[:, :6]
        elif mode == "pd_ee_pose":
            pose = self.agent.controller.controllers["arm"].ee_pose_at_base
            hold[:, :3] = pose.p
            hold[:, 3:6] = quaternion_to_axis_angle(pose.q)
        hold[:, -1] = self.hold_gripper
        return hold

    def _step_action(self, action):
        # checked as given: a delay queue would hold a bad command back and fail a step later
        if isinstance(action, (torch.Tensor, np.ndarray)) and not bool(torch.isfinite(torch.as_tensor(action)).all()):
            raise ValueError(f"{type(self).__name__}: the action has non-finite values (NaN or inf): {action}")
        if isinstance(action, (torch.Tensor, np.ndarray)) and self.action_delay.steps > 0:
            action = torch.as_tensor(action, dtype=torch.float32, device=self.device).reshape(self.num_envs, -1)
            action = self.action_delay(action, self.hold_action())
        return super()._step_action(action)

    def _get_obs_sensor_data(self, apply_texture_transforms: bool = True) -> dict:
        return self.disturbances.perturb_images(super()._get_obs_sensor_data(apply_texture_transforms))

    def get_sensor_params(self) -> dict:
        return self.disturbances.nominal_sensor_params(super().get_sensor_params())

    def _before_control_step(self):
        self.disturbances.before_control_step(self)

    def _before_simulation_step(self):
        self.disturbances.before_simulation_step(self)

    def _after_simulation_step(self):
        self.agent.ft_sensor.accumulate()

    def evaluate(self) -> dict[str, Any]:
        # ManiSkill and wrappers may evaluate a state more than once; only the
        # first evaluation after a control step updates the running metrics.
        steps = torch.as_tensor(self._elapsed_steps, device=self.device).to(torch.int32)
        fresh = steps != self._evaluated_step
        self._evaluated_step = torch.where(fresh, steps, self._evaluated_step)
        info = self._evaluate_task(fresh)
        success = info.get("success", torch.zeros(self.num_envs, dtype=torch.bool, device=self.device))
        tcp_pose = self.agent.tcp_pose.raw_pose
        error = distance_to_polyline(tcp_pose[:, :3], self.reference_path)
        self._path_error_sum += torch.where(fresh, error, torch.zeros_like(error))
        self._path_steps += fresh.float()
        self._peak_force = torch.maximum(self._peak_force, self._task_contact_force())
        elapsed = steps.float() * self.control_timestep
        self._completion_time = torch.where(success & torch.isnan(self._completion_time), elapsed, self._completion_time)
        info.update(success=success, tcp_pose=tcp_pose, completion_time=self._completion_time.clone(),
                    path_deviation=1000.0 * self._path_error_sum / self._path_steps.clamp(min=1),
                    peak_contact_force=self._peak_force.clone())
        return info

    def get_state_dict(self):
        """ManiSkill's simulation state plus the F/T sensor's (its last reading and filter memory), so that
        ``set_state_dict`` restores the observation too."""
        state = super().get_state_dict()
        state["ft_sensor"] = self.agent.ft_sensor.state()
        return state

    def set_state_dict(self, state: dict, env_idx: Optional[torch.Tensor] = None):
        state = dict(state)
        sensor = state.pop("ft_sensor", None)  # absent in trajectories recorded before it was state
        super().set_state_dict(state, env_idx)
        if sensor is not None:
            self.agent.ft_sensor.set_state(sensor, env_idx)

    def set_state(self, state, env_idx: Optional[torch.Tensor] = None):
        """Set the flat state vector of ``get_state`` (``get_state_dict`` flattened), the F/T sensor's included."""
        # ManiSkill's flat set_state rebuilds only the actors and articulations from the vector's head and drops
        # the rest, the sensor's state with it; the whole vector is read back here, in the layout of the state
        # dict ManiSkill keeps from load for that (get_state_dict itself fails mid-reset, where ManiSkill sets a
        # flat state before a target controller has a target)
        state = common.to_tensor(state, device=self.device)
        if state.ndim == 1:
            state = state[None]
        layout = self._init_raw_state
        if state.shape[-1] != common.flatten_state_dict(layout, use_torch=True).shape[-1]:
            return super().set_state(state, env_idx)  # a vector without the sensor's state (recorded before it was)
        self.set_state_dict(unflatten_state(layout, state), env_idx)

    def target_pose(self) -> torch.Tensor:
        """(N, 7) pose (position, wxyz) of the body the task is about, the ``visual_target_actor``: privileged
        state, from which :mod:`bvcf.envs` derives the noisy object-pose estimate of state-based policies."""
        return getattr(self, self.visual_target_attribute).pose.raw_pose

    visual_target_attribute = "obj"
    """the attribute holding the ``visual_target_actor``"""

    @classmethod
    def servo_target_from(cls, target_position: torch.Tensor, tcp_position: torch.Tensor,
                          held_pose: Optional[torch.Tensor] = None) -> torch.Tensor:
        """(N, 3) m, world: the task scaffold's ``target_position`` label, from the ``visual_target_actor``'s
        position, the TCP's and the ``visual_held_actor``'s (N, 7) pose: the target itself, or where a held actor
        is named, the TCP position that puts its working point there. One definition for the live state
        (:meth:`servo_target`) and the recorded one (:func:`bvcf.data.dataset.load_demonstrations`)."""
        if cls.visual_held_actor is None:
            return target_position
        return target_position + tcp_position - cls.held_point(held_pose)

    def servo_target(self) -> torch.Tensor:
        """(N, 3) m, world: :meth:`servo_target_from` in the current state."""
        held = None if self.visual_held_actor is None else self.scene.actors[self.visual_held_actor].pose.raw_pose
        return self.servo_target_from(self.target_pose()[:, :3], self.agent.tcp_pose.p, held)

    def _evaluate_task(self, fresh: torch.Tensor) -> dict[str, torch.Tensor]:
        """The task's own info; ``fresh`` marks the envs whose state is new since the last call."""
        return {}

    def _task_contact_force(self) -> torch.Tensor:
        """(N,) the contact force whose peak the task reports, N."""
        return torch.zeros(self.num_envs, device=self.device)

    def can_still_succeed(self) -> torch.Tensor:
        """(N,) bool: whether the episode can still end in success. False once the task has lost what nothing
        gives back (the peg out of the hand on insertion, where no expert regrasps): a state past it has no
        label worth learning, so DAgger stops labelling there. True throughout by default."""
        return torch.ones(self.num_envs, dtype=torch.bool, device=self.device)

    def finger_contact_force(self) -> torch.Tensor:
        """(N,) the larger net contact force on the two fingers."""
        return torch.linalg.norm(self.agent.pad_contact_forces(), dim=-1).max(1).values

    @staticmethod
    def pose_of(info: dict, key: str, body) -> torch.Tensor:
        """(N, 7) pose of ``body`` as this evaluation read it (``info[key]``), or read now where the info lacks
        it. The evaluation reads each pose the step needs once: the observation and the reward, computed from
        its info in the same state, take them from there (a read through ManiSkill's pose wrappers costs about
        15 us, and a grasp step read about twelve)."""
        return info[key] if key in info else body.pose.raw_pose

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.pose_of(info, "tcp_pose", self.agent.tcp),
                    ft_wrench=self.agent.ft_sensor.read(self.disturbances.streams("ft_sensor")))

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return torch.zeros(self.num_envs, device=self.device)

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info)


def unflatten_state(layout: dict, flat: torch.Tensor) -> dict:
    """The state dict of ``layout``'s keys and shapes (nested dicts of (N, D) or (N,) tensors) holding the entries
    of ``flat`` (N, total), laid out as ManiSkill's ``flatten_state_dict`` flattens ``layout``: the inverse of
    that flattening."""
    start = 0

    def take(node: dict) -> dict:
        nonlocal start
        out = {}
        for key, value in node.items():
            if isinstance(value, dict):
                out[key] = take(value)
                continue
            value = torch.as_tensor(value)
            width = 1 if value.ndim == 1 else value.shape[-1]
            piece = flat[:, start:start + width]
            out[key] = piece[:, 0] if value.ndim == 1 else piece
            start += width
        return out

    return take(layout)


def sample_planar_pose(rng, count: int, center, half, yaw_range: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions uniform in ``center +- half`` (x, y) and yaws uniform in
    [-yaw_range, yaw_range) from a batched episode rng; returns xy (count, 2)
    and the wxyz quaternions (count, 4) of those yaws."""
    xy = torch.as_tensor(rng.uniform(-1.0, 1.0, size=(2,)), dtype=torch.float32).reshape(count, 2)
    xy = xy * torch.tensor(half) + torch.tensor(center)
    yaw = torch.as_tensor(rng.uniform(-yaw_range, yaw_range), dtype=torch.float32).reshape(count)
    zero = torch.zeros(count)
    return xy, torch.stack([torch.cos(yaw / 2), zero, zero, torch.sin(yaw / 2)], dim=1)


def time_aligned_error(positions, reference) -> float:
    """The trajectory error of an episode, mm: the mean over its control steps t of the distance from the TCP
    position at t (``positions``, (T, 3) m, before each step's action) to where the privileged scripted expert's
    TCP is at t on the same seed and disturbance draws (``reference``, (R, 3) m), its last position once it has
    finished (:func:`bvcf.tasks.experts.expert_reference`). A policy that stands still or wanders scores the
    distance the expert covers; one that does what the expert does, when it does it, scores 0."""
    positions, reference = np.asarray(positions, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if len(positions) == 0 or len(reference) == 0:
        return float("nan")
    aligned = reference[np.minimum(np.arange(len(positions)), len(reference) - 1)]
    return float(1000.0 * np.linalg.norm(positions - aligned, axis=1).mean())


def distance_to_polyline(points: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
    """(N,) distance of points (N, 3) to the polylines path (N, K, 3)."""
    start, end = path[:, :-1], path[:, 1:]
    segment = end - start
    length2 = (segment**2).sum(-1).clamp(min=1e-12)
    t = (((points[:, None] - start) * segment).sum(-1) / length2).clamp(0, 1)
    nearest = start + t[..., None] * segment
    return torch.linalg.norm(points[:, None] - nearest, dim=-1).min(1).values


@register_env("UR5eTable-v1", max_episode_steps=200)
class UR5eTableSandboxEnv(UR5eTableEnv):
    """**Task Description:** none; a UR5e on an empty table, for trying the robot,
    its controllers and sensors, and as the scene of custom tasks.

    **Randomizations:** none; the robot starts in its ``ready`` keyframe.

    **Success Conditions:** none (no success signal, zero reward).
    """
