"""Scene effects: the lights' intensity, colour and direction, the moving occluder, the cameras' calibration
error. All drawn per episode from the env's own generators (one per effect, and per camera) and updated each
control step."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Optional

import numpy as np
import sapien
import torch

from mani_skill.envs.utils.observations import ALL_VISUAL_TEXTURES
from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_matrix, matrix_to_quaternion
from mani_skill.utils.structs.pose import Pose

from .config import DisturbanceConfig

if TYPE_CHECKING:
    from .driver import EpisodeStreams

OCCLUDER_PERIOD_S = 3.0  # s for one back-and-forth sweep
OCCLUDER_SWEEP = 0.2  # m either side of the line of sight
OCCLUDER_DEPTH_FRACTION = 0.45  # of the way from the scene camera to the workspace centre
OCCLUDER_PARK = (0.0, 0.0, -3.0)  # below the floor, out of every view
UP = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
# ROS-style camera body frame (x forward) -> OpenCV (z forward), as ManiSkill's extrinsics use it
ROS_TO_CV = torch.tensor([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=torch.float64).T


def unit_vectors(n: int, generator: torch.Generator) -> torch.Tensor:
    v = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return v / v.norm(dim=-1, keepdim=True).clamp(min=1e-9)


def rotation_about(axis: torch.Tensor, angle) -> torch.Tensor:
    """(3, 3) rotation by ``angle`` rad about the unit ``axis`` (3,)."""
    return axis_angle_to_matrix(axis * torch.as_tensor(angle, dtype=axis.dtype))


def renders(env) -> bool:
    """Whether ``env`` renders anything: camera textures in its observations, or a render mode."""
    visual = env.obs_mode_struct.visual
    return env.render_mode is not None or any(getattr(visual, texture) for texture in ALL_VISUAL_TEXTURES)


def _matrix_to_pose(m: torch.Tensor):
    return sapien.Pose(m[:3, 3].tolist(), matrix_to_quaternion(m[:3, :3]).tolist())


def _pose_to_matrix(pose) -> torch.Tensor:
    return torch.as_tensor(pose.to_transformation_matrix(), dtype=torch.float64)


GL_TO_ROS = _pose_to_matrix(sapien.Pose(q=[-0.5, -0.5, 0.5, 0.5]))


def _shortest_rotation_quat(direction: torch.Tensor) -> list[float]:
    return list(sapien.math.shortest_rotation(np.array([1.0, 0.0, 0.0]), direction.numpy().astype(np.float64)))


class SceneEffects:
    """Lights, occluder and camera jitter of a :class:`DisturbanceConfig` in a running scene."""

    def __init__(self, config: DisturbanceConfig, num_envs: int):
        self.config = config
        self.num_envs = n = num_envs
        self.light_scale = torch.ones(n, dtype=torch.float64)
        self.light_color = torch.ones(n, 3, dtype=torch.float64)
        self.light_tilt = torch.eye(3, dtype=torch.float64).repeat(n, 1, 1)
        self.light_phase = torch.zeros(n, dtype=torch.float64)
        self.occluding = torch.zeros(n, dtype=torch.bool)
        self.occluder_phase = torch.zeros(n, dtype=torch.float64)
        self.camera_jitter: dict[str, torch.Tensor] = {}  # uid -> (n, 4, 4), true = nominal @ jitter
        self.nominal_camera_poses: dict[str, list] = {}
        self.lights: list[list] = []
        self.nominal_lights: list[list[tuple]] = []
        self.occluder = None
        self.occluded = torch.zeros(n, dtype=torch.bool)
        """per env: the occluder is within half its sweep of the scene camera's line of sight"""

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
        # ManiSkill's RenderCamera.set_local_pose sets every sub-scene's camera alike; a per-env pose needs the
        # per-scene render cameras it holds
        self.nominal_camera_poses = {uid: [cam.get_local_pose() for cam in sensor.camera._render_cameras]
                                     for uid, sensor in sensors.items() if hasattr(sensor, "camera")}
        self.camera_jitter = {uid: torch.eye(4, dtype=torch.float64).repeat(self.num_envs, 1, 1)
                              for uid in self.nominal_camera_poses}

    # episodes -------------------------------------------------------------------
    def reset(self, env, i: int, streams: EpisodeStreams) -> None:
        """Draw env ``i``'s episode: light scale, colour, tilt and phase, whether and when the occluder sweeps,
        each camera's calibration error; the lights, the occluder and each camera from a stream of their own."""
        c = self.config
        lights = streams("lights")[i]
        u = torch.rand(6, generator=lights, dtype=torch.float64)
        self.light_scale[i] = 1 + c.light_intensity_range * (2 * u[0] - 1)
        self.light_color[i] = 1 + c.light_color_jitter * (2 * u[1:4] - 1)
        tilt_axis = torch.nn.functional.normalize(torch.cross(unit_vectors(1, lights)[0], UP, dim=0), dim=0)
        self.light_tilt[i] = rotation_about(tilt_axis, math.radians(c.light_direction_jitter_deg) * u[4])
        self.light_phase[i] = 2 * math.pi * u[5]
        occluding, phase = torch.rand(2, generator=streams("occluder")[i], dtype=torch.float64).tolist()
        self.occluding[i] = occluding < c.occlusion_prob
        self.occluder_phase[i] = 2 * math.pi * phase
        for uid, poses in self.nominal_camera_poses.items():
            generator = streams("camera_jitter", uid)[i]
            jitter = torch.eye(4, dtype=torch.float64)
            jitter[:3, :3] = rotation_about(unit_vectors(1, generator)[0], math.radians(c.camera_rotation_jitter_deg))
            jitter[:3, 3] = unit_vectors(1, generator)[0] * c.camera_position_jitter_mm / 1000.0
            self.camera_jitter[uid][i] = jitter
            if self.moves_cameras:
                camera = env.scene.sensors[uid].camera
                camera._render_cameras[i].set_local_pose(_matrix_to_pose(_pose_to_matrix(poses[i]) @ jitter))
                camera._cached_local_pose = None  # what RenderCamera.set_local_pose clears after a change

    def update(self, env, env_idx: Optional[torch.Tensor] = None) -> None:
        """Lights and the occluder at the envs' current time, where something renders (camera observations, a
        render mode): neither has a collision shape, so neither changes what the physics does, and setting them
        per env was a fifth (the lights) and a tenth (the occluder) of a state-observation step of
        UR5eDynamicOps-v1. Whether the occluder is in the line of sight (the ``occluded`` event) is kept always."""
        c = self.config
        t = env.elapsed_steps.double().cpu() * env.control_timestep
        idx = range(self.num_envs) if env_idx is None else env_idx.tolist()
        rendering = renders(env)
        if self.changes_lighting and rendering:
            period = c.light_change_period_s
            drift = torch.sin(2 * math.pi * t / period + self.light_phase) if period > 0 else torch.zeros_like(t)
            scale = (self.light_scale * (1 + c.light_intensity_range * drift)).clamp(min=0.05)
            swing = math.radians(c.light_direction_jitter_deg) * drift
            for i in idx:
                turn = rotation_about(UP, swing[i]) @ self.light_tilt[i]
                ambient = self.nominal_ambient[i] * scale[i] * self.light_color[i]
                env.scene.sub_scenes[i].render_system.ambient_light = ambient.clamp(min=0).tolist()
                for light, (color, direction) in zip(self.lights[i], self.nominal_lights[i]):
                    light.color = (color * scale[i] * self.light_color[i]).clamp(min=0).tolist()
                    pose = light.entity_pose
                    pose.q = _shortest_rotation_quat(turn @ direction)
                    light.entity_pose = pose
        if self.occluder is not None:
            sweep = torch.sin(2 * math.pi * t / OCCLUDER_PERIOD_S + self.occluder_phase)
            self.occluded = self.occluding & (sweep.abs() < 0.5)
            if not rendering:
                return
            eye, target = (torch.tensor(v, dtype=torch.float64) for v in env.occlusion_line_of_sight)
            sight = target - eye
            lateral = torch.nn.functional.normalize(torch.cross(sight, UP, dim=0), dim=0)
            centre = eye + OCCLUDER_DEPTH_FRACTION * sight
            p = centre + OCCLUDER_SWEEP * sweep[:, None] * lateral
            p[~self.occluding] = torch.tensor(OCCLUDER_PARK, dtype=torch.float64)
            # during a partial reset ManiSkill writes poses of the envs being reset only
            self.occluder.set_pose(Pose.create_from_pq(p[list(idx)].float().to(env.device)))

    # observations ---------------------------------------------------------------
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
