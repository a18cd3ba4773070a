"""One config object for every perturbation of our tasks, with presets.

    gym.make("UR5eGrasp-v1", disturbance="moderate")                # a preset
    gym.make("UR5eGrasp-v1", disturbance="strong", rgb_noise_std=4)  # a preset, one knob changed

Every knob is a field of :class:`DisturbanceConfig`; any field can be passed
to ``gym.make`` as a keyword and overrides the preset. Random draws come from
a generator seeded with the episode seed, so every method evaluated on the
same seeds sees the same disturbances.

How each knob acts (all per environment, all drawn from a generator seeded
with that environment's episode seed):

- ``rgb_noise_std``: additive Gaussian noise on every RGB pixel, each frame.
- ``depth_noise_coeff``, ``depth_dropout_prob``: RealSense-D435-like depth
  error with std ``coeff * z^2`` and pixels that read 0 (no return), each frame.
- ``light_*``: the illumination (key directional light and ambient) is scaled per episode
  by ``u0 ~ U[1 - r, 1 + r]`` and within the episode by
  ``1 + r sin(2 pi t / period + phase)``, clipped at 5%; its colour per channel by
  ``1 + U[-c, c]``; the key light's direction is tilted by up to ``light_direction_jitter_deg``
  per episode and swings about the vertical by that angle with the same period.
- ``occlusion_prob``, ``occluder_size``: with this probability per episode a
  dark box of that edge sweeps back and forth (period ``OCCLUDER_PERIOD_S``)
  across the scene camera's line of sight to the workspace centre, hiding
  the workspace part of the time. It has no collision shape.
- ``camera_*_jitter``: calibration error. Each camera's true pose is its
  nominal pose moved by exactly ``camera_position_jitter_mm`` in a random
  direction and turned by exactly ``camera_rotation_jitter_deg`` about a random
  axis, per episode, while the reported ``sensor_param`` extrinsics stay nominal.
- ``push_*``: pushes start as a Poisson process of rate ``push_rate_hz``; each
  picks the object (when the task has one) or the arm with equal odds (only
  one of them when the other's magnitude is 0). An
  arm push is a horizontal force of ``push_force_n`` on the wrist for
  ``PUSH_DURATION_S``, applied as joint torques ``J^T F``; an object push is a
  horizontal velocity change of ``push_object_speed``.
- ``action_delay_steps``: a FIFO between the policy and the controller.
- ``ft_*_noise_std``: white noise on the wrist force/torque reading.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Optional, Union

import numpy as np
import sapien
import torch

from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion
from mani_skill.utils.structs.pose import Pose

from bvcf.agents.ur5e.kinematics import position_jacobian

# D435 depth RMS error grows with distance squared:
# sigma_z = z^2 * subpixel / (focal_px * baseline); with a 0.08 px subpixel,
# 50 mm baseline and about 380 px focal length at 640 x 480 this is 0.0042 z^2.
D435_DEPTH_NOISE_COEFF = 0.0042  # 1/m


@dataclass(frozen=True)
class DisturbanceConfig:
    rgb_noise_std: float = 0.0
    """std of additive Gaussian noise on RGB, in 0-255 intensity units"""
    depth_noise_coeff: float = 0.0
    """depth noise std = coeff * z^2 (m, z in m); ``D435_DEPTH_NOISE_COEFF`` is a D435"""
    depth_dropout_prob: float = 0.0
    """probability that a depth pixel reads 0 (no return)"""
    light_intensity_range: float = 0.0
    """relative range of the key light's intensity, drawn per episode and drifting within it"""
    light_color_jitter: float = 0.0
    """per-channel relative jitter of the key light's colour"""
    light_direction_jitter_deg: float = 0.0
    light_change_period_s: float = 0.0
    """period of the within-episode light drift; 0 for none"""
    occlusion_prob: float = 0.0
    """probability per episode that a moving occluder crosses the cameras' view"""
    occluder_size: float = 0.0
    """edge of the occluder, m"""
    camera_position_jitter_mm: float = 0.0
    """calibration error of the camera extrinsics, per episode"""
    camera_rotation_jitter_deg: float = 0.0
    push_force_n: float = 0.0
    """N, horizontal force of a push on the arm's wrist"""
    push_object_speed: float = 0.0
    """m/s, horizontal velocity change of a push on the object"""
    push_rate_hz: float = 0.0
    """mean number of pushes per second (Poisson)"""
    action_delay_steps: int = 0
    """control steps between a policy's action and its execution"""
    ft_force_noise_std: float = 0.0
    """N, white noise on each force axis of the wrist sensor"""
    ft_torque_noise_std: float = 0.0
    """N m"""

    def __post_init__(self):
        for f in fields(self):
            low, high = FIELD_RANGES.get(f.name, (0.0, math.inf))
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) \
                    or not low <= value <= high:
                upper = f"{high}]" if math.isfinite(high) else "inf), finite"
                raise ValueError(f"DisturbanceConfig.{f.name} = {value!r} is out of range; valid: [{low}, {upper}")
        if not float(self.action_delay_steps).is_integer():
            raise ValueError(f"DisturbanceConfig.action_delay_steps must be an integer, got {self.action_delay_steps!r}")


FIELD_RANGES: dict[str, tuple[float, float]] = {
    "depth_dropout_prob": (0.0, 1.0),
    "occlusion_prob": (0.0, 1.0),
    "light_intensity_range": (0.0, 1.0),
    "light_color_jitter": (0.0, 1.0),
    "light_direction_jitter_deg": (0.0, 90.0),
    "camera_rotation_jitter_deg": (0.0, 45.0),
    "action_delay_steps": (0, 50),
}
FIELD_NAMES = frozenset(f.name for f in fields(DisturbanceConfig))

PRESETS: dict[str, DisturbanceConfig] = {
    "none": DisturbanceConfig(),
    "moderate": DisturbanceConfig(
        rgb_noise_std=3.0, depth_noise_coeff=D435_DEPTH_NOISE_COEFF, depth_dropout_prob=0.01,
        light_intensity_range=0.3, light_color_jitter=0.1, light_direction_jitter_deg=15.0, light_change_period_s=4.0,
        occlusion_prob=0.3, occluder_size=0.06, camera_position_jitter_mm=3.0, camera_rotation_jitter_deg=1.0,
        push_force_n=20.0, push_object_speed=0.05, push_rate_hz=0.3, action_delay_steps=1, ft_force_noise_std=0.2, ft_torque_noise_std=0.01),
    "strong": DisturbanceConfig(
        rgb_noise_std=8.0, depth_noise_coeff=2 * D435_DEPTH_NOISE_COEFF, depth_dropout_prob=0.05,
        light_intensity_range=0.6, light_color_jitter=0.25, light_direction_jitter_deg=35.0, light_change_period_s=2.0,
        occlusion_prob=0.7, occluder_size=0.1, camera_position_jitter_mm=8.0, camera_rotation_jitter_deg=3.0,
        push_force_n=50.0, push_object_speed=0.15, push_rate_hz=0.6, action_delay_steps=2, ft_force_noise_std=0.6, ft_torque_noise_std=0.03),
}


DEFAULT_LEVEL = "default"
"""the evaluation level that means each task's own preset (``default_disturbance``: none for grasp and peg
insertion, moderate for dynamic operations)"""


def level_disturbance(level: str) -> Optional[str]:
    """The ``disturbance`` kwarg of an evaluation level: None (the task's own) for :data:`DEFAULT_LEVEL`."""
    return None if level == DEFAULT_LEVEL else level


def resolve_disturbance(disturbance: Union[str, DisturbanceConfig, None] = "none", **overrides) -> DisturbanceConfig:
    """A preset name or a config, with any fields overridden."""
    if disturbance is None:
        disturbance = "none"
    if isinstance(disturbance, str):
        if disturbance not in PRESETS:
            raise ValueError(f"unknown disturbance level {disturbance!r}; valid: {', '.join(PRESETS)}")
        disturbance = PRESETS[disturbance]
    unknown = set(overrides) - FIELD_NAMES
    if unknown:
        raise ValueError(f"unknown disturbance fields {sorted(unknown)}; valid: {', '.join(sorted(FIELD_NAMES))}")
    return dataclasses.replace(disturbance, **overrides)


def perturb_rgb(rgb: torch.Tensor, std: float, generator: torch.Generator) -> torch.Tensor:
    """uint8 (..., 3) image with additive Gaussian noise, clipped to [0, 255]."""
    if std <= 0:
        return rgb
    noise = torch.randn(rgb.shape, generator=generator) * std
    return (rgb.float() + noise.to(rgb.device)).round().clamp(0, 255).to(torch.uint8)


def perturb_depth(depth_mm: torch.Tensor, coeff: float, dropout: float, generator: torch.Generator) -> torch.Tensor:
    """int16 depth in mm with D435-like noise (std = coeff z^2) and dropouts to 0."""
    if coeff <= 0 and dropout <= 0:
        return depth_mm
    z = depth_mm.float() / 1000.0
    noisy = z + torch.randn(z.shape, generator=generator).to(z.device) * coeff * z**2
    out = torch.where(depth_mm > 0, (noisy * 1000.0).round().clamp(0, 32767), torch.zeros_like(noisy))
    if dropout > 0:
        drop = torch.rand(z.shape, generator=generator).to(z.device) < dropout
        out = torch.where(drop, torch.zeros_like(out), out)
    return out.to(torch.int16)


class ActionDelay:
    """A FIFO that executes each action ``steps`` control steps after it was
    given; before the first one arrives the robot gets the ``hold`` action."""

    def __init__(self, steps: int):
        self.steps = int(steps)
        self.queue: list[torch.Tensor] = []

    def reset(self, env_idx: Optional[torch.Tensor], hold: torch.Tensor) -> None:
        """Forget the queued actions of the reset environments (all if None)."""
        if env_idx is None:
            self.queue = []
        for queued in self.queue:
            queued[env_idx] = hold[env_idx]

    def __call__(self, action: torch.Tensor, hold: torch.Tensor) -> torch.Tensor:
        if self.steps == 0:
            return action
        self.queue.append(action.clone())
        if len(self.queue) > self.steps:
            return self.queue.pop(0)
        return hold


OCCLUDER_PERIOD_S = 3.0  # s for one back-and-forth sweep
OCCLUDER_SWEEP = 0.2  # m either side of the line of sight
OCCLUDER_DEPTH_FRACTION = 0.45  # of the way from the scene camera to the workspace centre
OCCLUDER_PARK = (0.0, 0.0, -3.0)  # below the floor, out of every view
EVENTS = ("object_push", "arm_push", "occluded")
"""Disturbance events reported per control step: an object velocity kick began, a wrist force is
acting, the occluder is within half its sweep of the scene camera's line of sight."""
PUSH_DURATION_S = 0.2
UP = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
# ROS-style camera body frame (x forward) -> OpenCV (z forward), as ManiSkill's extrinsics use it
ROS_TO_CV = torch.tensor([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=torch.float64).T


def _unit_vectors(n: int, generator: torch.Generator) -> torch.Tensor:
    v = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return v / v.norm(dim=-1, keepdim=True).clamp(min=1e-9)


def _axis_angle_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' rotation, batched: axis (..., 3) unit, angle (...) rad."""
    k = torch.zeros(*axis.shape[:-1], 3, 3, dtype=axis.dtype)
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - k.transpose(-1, -2)
    a = angle[..., None, None]
    return torch.eye(3, dtype=axis.dtype) + torch.sin(a) * k + (1 - torch.cos(a)) * (k @ k)


def _matrix_to_pose(m: torch.Tensor):
    return sapien.Pose(m[:3, 3].tolist(), matrix_to_quaternion(m[:3, :3]).tolist())


def _pose_to_matrix(pose) -> torch.Tensor:
    return torch.as_tensor(pose.to_transformation_matrix(), dtype=torch.float64)


GL_TO_ROS = _pose_to_matrix(sapien.Pose(q=[-0.5, -0.5, 0.5, 0.5]))


class DisturbanceDriver:
    """Applies a :class:`DisturbanceConfig` to a running ManiSkill scene.

    The env calls ``build_occluder`` and ``attach_lights`` while loading,
    ``capture_cameras`` after each reconfiguration, ``reset`` for the
    environments being reset, ``before_control_step`` and
    ``before_simulation_step`` while stepping, and passes observations through
    ``perturb_images`` and ``nominal_sensor_params``.
    """

    def __init__(self, config: DisturbanceConfig, num_envs: int):
        self.config = config
        self.num_envs = n = num_envs
        self.generators = [torch.Generator() for _ in range(n)]
        self.light_scale = torch.ones(n, dtype=torch.float64)
        self.light_color = torch.ones(n, 3, dtype=torch.float64)
        self.light_tilt = torch.eye(3, dtype=torch.float64).repeat(n, 1, 1)
        self.light_phase = torch.zeros(n, dtype=torch.float64)
        self.occluding = torch.zeros(n, dtype=torch.bool)
        self.occluder_phase = torch.zeros(n, dtype=torch.float64)
        self.push_steps_left = torch.zeros(n, dtype=torch.long)
        self.push_force = torch.zeros(n, 3, dtype=torch.float64)
        self.arm_torque: Optional[torch.Tensor] = None
        self.camera_jitter: dict[str, torch.Tensor] = {}  # uid -> (n, 4, 4), true = nominal @ jitter
        self.nominal_camera_poses: dict[str, list] = {}
        self.lights: list[list] = []
        self.nominal_lights: list[list[tuple]] = []
        self.occluder = None
        self.events = {name: torch.zeros(n, dtype=torch.bool) for name in EVENTS}
        """what happened in each env during the last control step (see :data:`EVENTS`)"""

    @property
    def moves_cameras(self) -> bool:
        return self.config.camera_position_jitter_mm > 0 or self.config.camera_rotation_jitter_deg > 0

    @property
    def changes_lighting(self) -> bool:
        c = self.config
        return c.light_intensity_range > 0 or c.light_color_jitter > 0 or c.light_direction_jitter_deg > 0

    # loading -------------------------------------------------------------------
    def build_occluder(self, scene) -> None:
        if self.config.occlusion_prob <= 0 or self.config.occluder_size <= 0:
            return
        builder = scene.create_actor_builder()
        half = [self.config.occluder_size / 2] * 3
        builder.add_box_visual(half_size=half, material=sapien.render.RenderMaterial(base_color=[0.12, 0.12, 0.13, 1.0]))
        builder.initial_pose = sapien.Pose(p=list(OCCLUDER_PARK))
        self.occluder = builder.build_kinematic(name="occluder")

    def attach_lights(self, scene) -> None:
        self.lights, self.nominal_lights = [], []
        self.nominal_ambient = [torch.tensor(sub_scene.render_system.ambient_light, dtype=torch.float64)
                                for sub_scene in scene.sub_scenes]
        for sub_scene in scene.sub_scenes:
            lights = [c for e in sub_scene.entities for c in e.components
                      if isinstance(c, sapien.render.RenderDirectionalLightComponent)]
            self.lights.append(lights)
            self.nominal_lights.append([(torch.tensor(light.color, dtype=torch.float64),
                                         _pose_to_matrix(light.entity_pose)[:3, 0]) for light in lights])

    def capture_cameras(self, sensors: dict) -> None:
        self.nominal_camera_poses = {uid: [cam.get_local_pose() for cam in sensor.camera._render_cameras]
                                     for uid, sensor in sensors.items() if hasattr(sensor, "camera")}
        self.camera_jitter = {uid: torch.eye(4, dtype=torch.float64).repeat(self.num_envs, 1, 1)
                              for uid in self.nominal_camera_poses}

    # episodes -------------------------------------------------------------------
    def reset(self, env, env_idx: torch.Tensor) -> None:
        c = self.config
        seeds = env._episode_seed if env._episode_seed is not None else np.zeros(self.num_envs, dtype=np.int64)
        for i in env_idx.tolist():
            gen = self.generators[i]
            gen.manual_seed(int(seeds[i]) * 2 + 1)  # a stream of its own, apart from the task's numpy draws
            u = torch.rand(8, generator=gen, dtype=torch.float64)
            self.light_scale[i] = 1 + c.light_intensity_range * (2 * u[0] - 1)
            self.light_color[i] = 1 + c.light_color_jitter * (2 * u[1:4] - 1)
            tilt_axis = torch.nn.functional.normalize(torch.cross(_unit_vectors(1, gen)[0], UP, dim=0), dim=0)
            self.light_tilt[i] = _axis_angle_matrix(tilt_axis, math.radians(c.light_direction_jitter_deg) * u[4])
            self.light_phase[i] = 2 * math.pi * u[5]
            self.occluding[i] = bool(u[6] < c.occlusion_prob)
            self.occluder_phase[i] = 2 * math.pi * u[7]
            self.push_steps_left[i] = 0
            for uid, poses in self.nominal_camera_poses.items():
                jitter = torch.eye(4, dtype=torch.float64)
                jitter[:3, :3] = _axis_angle_matrix(_unit_vectors(1, gen)[0],
                                                    torch.tensor(math.radians(c.camera_rotation_jitter_deg), dtype=torch.float64))
                jitter[:3, 3] = _unit_vectors(1, gen)[0] * c.camera_position_jitter_mm / 1000.0
                self.camera_jitter[uid][i] = jitter
                if self.moves_cameras:
                    camera = env.scene.sensors[uid].camera
                    camera._render_cameras[i].set_local_pose(_matrix_to_pose(_pose_to_matrix(poses[i]) @ jitter))
                    camera._cached_local_pose = None
        if self.arm_torque is not None:
            self.arm_torque[env_idx] = 0
        self.update_scene(env, env_idx)

    def update_scene(self, env, env_idx: Optional[torch.Tensor] = None) -> None:
        """Lights and the occluder at the envs' current time."""
        c = self.config
        t = env._elapsed_steps.double().cpu() * env.control_timestep
        idx = range(self.num_envs) if env_idx is None else env_idx.tolist()
        if self.changes_lighting:
            period = c.light_change_period_s
            drift = torch.sin(2 * math.pi * t / period + self.light_phase) if period > 0 else torch.zeros_like(t)
            scale = (self.light_scale * (1 + c.light_intensity_range * drift)).clamp(min=0.05)
            swing = math.radians(c.light_direction_jitter_deg) * drift
            for i in idx:
                turn = _axis_angle_matrix(UP, swing[i]) @ self.light_tilt[i]
                ambient = self.nominal_ambient[i] * scale[i] * self.light_color[i]
                env.scene.sub_scenes[i].render_system.ambient_light = ambient.clamp(min=0).tolist()
                for light, (color, direction) in zip(self.lights[i], self.nominal_lights[i]):
                    light.color = (color * scale[i] * self.light_color[i]).clamp(min=0).tolist()
                    pose = light.entity_pose
                    pose.q = _shortest_rotation_quat(turn @ direction)
                    light.entity_pose = pose
        if self.occluder is not None:
            eye, target = (torch.tensor(v, dtype=torch.float64) for v in env.occlusion_line_of_sight)
            sight = target - eye
            lateral = torch.nn.functional.normalize(torch.cross(sight, UP, dim=0), dim=0)
            sweep = torch.sin(2 * math.pi * t / OCCLUDER_PERIOD_S + self.occluder_phase)
            centre = eye + OCCLUDER_DEPTH_FRACTION * sight
            p = centre + OCCLUDER_SWEEP * sweep[:, None] * lateral
            p[~self.occluding] = torch.tensor(OCCLUDER_PARK, dtype=torch.float64)
            self.events["occluded"] = self.occluding & (sweep.abs() < 0.5)
            # during a partial reset ManiSkill writes poses of the envs being reset only
            self.occluder.set_pose(Pose.create_from_pq(p[list(idx)].float().to(env.device)))

    def before_control_step(self, env) -> None:
        c = self.config
        self.update_scene(env)
        self.events["object_push"] = torch.zeros(self.num_envs, dtype=torch.bool)
        self.events["arm_push"] = self.push_steps_left > 0
        if c.push_rate_hz <= 0 or (c.push_force_n <= 0 and c.push_object_speed <= 0):
            return
        probability = 1 - math.exp(-c.push_rate_hz * env.control_timestep)
        objects = getattr(env, "disturbed_object", None)
        kicks = torch.zeros(self.num_envs, 3)
        for i in range(self.num_envs):
            u = torch.rand(3, generator=self.generators[i], dtype=torch.float64)
            if self.push_steps_left[i] > 0 or u[0] >= probability:
                continue
            heading = 2 * math.pi * u[1]
            direction = torch.stack([torch.cos(heading), torch.sin(heading), torch.zeros_like(heading)])
            on_object = objects is not None and (c.push_force_n <= 0 or (c.push_object_speed > 0 and u[2] < 0.5))
            if on_object:
                kicks[i] = (direction * c.push_object_speed).float()
            else:
                self.push_force[i] = direction * c.push_force_n
                self.push_steps_left[i] = max(1, round(PUSH_DURATION_S / env.control_timestep))
        if objects is not None and bool((kicks != 0).any()):
            objects.set_linear_velocity(objects.get_linear_velocity() + kicks.to(env.device))
        pushing = self.push_steps_left > 0
        self.events["object_push"] = (kicks != 0).any(1)
        self.events["arm_push"] = pushing.clone()
        if self.arm_torque is None and not bool(pushing.any()):
            return
        qpos = env.agent.robot.get_qpos()[:, :6].double().cpu()
        jacobian = position_jacobian(qpos)
        forces = torch.where(pushing[:, None], self.push_force, torch.zeros_like(self.push_force))
        self.arm_torque = torch.einsum("nij,ni->nj", jacobian, forces)
        self.push_steps_left = (self.push_steps_left - 1).clamp(min=0)
        if env.gpu_sim_enabled:
            env.scene._gpu_apply_all()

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

    # observations ---------------------------------------------------------------
    def perturb_images(self, data: dict) -> dict:
        c = self.config
        for camera in data.values():
            for key, perturb, args in (("rgb", perturb_rgb, (c.rgb_noise_std,)),
                                       ("depth", perturb_depth, (c.depth_noise_coeff, c.depth_dropout_prob))):
                if key in camera and any(a > 0 for a in args):
                    camera[key] = torch.cat([perturb(camera[key][i:i + 1], *args, self.generators[i])
                                             for i in range(camera[key].shape[0])])
        return data

    def nominal_sensor_params(self, params: dict) -> dict:
        """Camera parameters as calibrated, i.e. without the extrinsic jitter."""
        if not self.moves_cameras:
            return params
        for uid, jitter in self.camera_jitter.items():
            if uid not in params:
                continue
            p = params[uid]
            device = p["extrinsic_cv"].device
            extrinsic = torch.eye(4, dtype=torch.float64).repeat(self.num_envs, 1, 1)
            extrinsic[:, :3, :] = p["extrinsic_cv"].double().cpu()
            extrinsic = ROS_TO_CV @ jitter @ torch.linalg.inv(ROS_TO_CV) @ extrinsic
            model = p["cam2world_gl"].double().cpu() @ torch.linalg.inv(GL_TO_ROS) @ torch.linalg.inv(jitter) @ GL_TO_ROS
            params[uid] = dict(p, extrinsic_cv=extrinsic[:, :3, :].float().to(device),
                               cam2world_gl=model.float().to(device))
        return params



def _shortest_rotation_quat(direction: torch.Tensor) -> list[float]:
    return list(sapien.math.shortest_rotation(np.array([1.0, 0.0, 0.0]), direction.numpy().astype(np.float64)))
