"""The UR5e with a parallel-jaw gripper and a wrist camera, as a ManiSkill agent (uid ``ur5e``)."""

from __future__ import annotations

import math
from copy import deepcopy

import numpy as np
import sapien
import torch

from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import (
    PDEEPosControllerConfig,
    PDEEPoseControllerConfig,
    PDJointPosControllerConfig,
    PDJointPosMimicControllerConfig,
    deepcopy_dict,
)
from mani_skill.agents.registration import register_agent
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils

from . import constants as C
from .ft_sensor import FTSensorConfig, WristFTSensor
from .urdf import urdf_path

# A RealSense D435's depth field of view is 87 x 58 degrees; we use its
# vertical angle for the (by default square) wrist image.
WRIST_CAMERA_FOVY = np.deg2rad(58.0)
WRIST_CAMERA_UID = "wrist_camera"


@register_agent()
class UR5e(BaseAgent):
    """Universal Robots UR5e with a Robotiq-2F-85-class gripper, a TCP link, a
    wrist RGB-D camera and a force/torque sensor frame at the tool flange.

    Control modes (arm, then gripper; gripper action -1 closes, +1 opens):
    ``pd_joint_pos``, ``pd_joint_delta_pos``, ``pd_ee_delta_pose``,
    ``pd_ee_target_delta_pose``.
    """

    uid = "ur5e"
    disable_self_collisions = True
    urdf_config = dict(
        _materials=dict(pad=dict(static_friction=C.GRIPPER_PAD_FRICTION,
                                 dynamic_friction=C.GRIPPER_PAD_FRICTION, restitution=0.0)),
        link={name: dict(material="pad", patch_radius=0.02, min_patch_radius=0.01)
              for name in ("left_finger", "right_finger")},
    )
    keyframes = dict(
        rest=Keyframe(pose=sapien.Pose(), qpos=np.array([*C.REST_QPOS, C.GRIPPER_FINGER_TRAVEL, C.GRIPPER_FINGER_TRAVEL])),
        ready=Keyframe(pose=sapien.Pose(), qpos=np.array([*C.READY_QPOS, C.GRIPPER_FINGER_TRAVEL, C.GRIPPER_FINGER_TRAVEL])),
    )
    arm_joint_names = list(C.ARM_JOINT_NAMES)
    gripper_joint_names = list(C.GRIPPER_JOINT_NAMES)
    ee_link_name = C.TCP_LINK

    arm_stiffness = 3e4
    arm_damping = 3e2
    gripper_stiffness = 1e3
    gripper_damping = 1e2

    wrist_camera_width = 128
    wrist_camera_height = 128

    @property
    def urdf_path(self) -> str:
        return urdf_path()

    @property
    def _sensor_configs(self):
        return [
            CameraConfig(
                uid=WRIST_CAMERA_UID,
                pose=sapien.Pose(),
                width=self.wrist_camera_width,
                height=self.wrist_camera_height,
                fov=WRIST_CAMERA_FOVY,
                near=0.01,
                far=4.0,
                mount=self.robot.links_map[C.CAMERA_LINK],
            )
        ]

    @property
    def _controller_configs(self):
        force_limit = list(C.JOINT_TORQUE_LIMITS)
        arm_common = dict(stiffness=self.arm_stiffness, damping=self.arm_damping, force_limit=force_limit)
        arm_pd_joint_pos = PDJointPosControllerConfig(
            self.arm_joint_names, lower=None, upper=None, normalize_action=False, **arm_common)
        arm_pd_joint_delta_pos = PDJointPosControllerConfig(
            self.arm_joint_names, lower=-0.1, upper=0.1, use_delta=True, **arm_common)
        arm_pd_joint_target_delta_pos = deepcopy(arm_pd_joint_delta_pos)
        arm_pd_joint_target_delta_pos.use_target = True
        arm_pd_ee_delta_pos = PDEEPosControllerConfig(
            joint_names=self.arm_joint_names, pos_lower=-0.1, pos_upper=0.1, ee_link=self.ee_link_name,
            urdf_path=self.urdf_path, **arm_common)
        # absolute TCP pose in the robot's base frame: position (m) and axis-angle rotation (rad)
        arm_pd_ee_pose = PDEEPoseControllerConfig(
            joint_names=self.arm_joint_names, pos_lower=-2.0, pos_upper=2.0, ee_link=self.ee_link_name, urdf_path=self.urdf_path, use_delta=False, normalize_action=False,
            **arm_common)
        arm_pd_ee_delta_pose = PDEEPoseControllerConfig(
            joint_names=self.arm_joint_names, pos_lower=-0.1, pos_upper=0.1, rot_lower=-0.1, rot_upper=0.1,
            ee_link=self.ee_link_name, urdf_path=self.urdf_path, **arm_common)
        arm_pd_ee_target_delta_pose = deepcopy(arm_pd_ee_delta_pose)
        arm_pd_ee_target_delta_pose.use_target = True
        gripper = PDJointPosMimicControllerConfig(
            self.gripper_joint_names,
            lower=-0.01,  # a target past closed keeps a grip force on thin objects
            upper=C.GRIPPER_FINGER_TRAVEL,
            stiffness=self.gripper_stiffness,
            damping=self.gripper_damping,
            force_limit=C.GRIPPER_MAX_FORCE / 2,
            mimic={self.gripper_joint_names[1]: {"joint": self.gripper_joint_names[0]}},
        )
        return deepcopy_dict(dict(
            pd_joint_pos=dict(arm=arm_pd_joint_pos, gripper=gripper),
            pd_joint_delta_pos=dict(arm=arm_pd_joint_delta_pos, gripper=gripper),
            pd_joint_target_delta_pos=dict(arm=arm_pd_joint_target_delta_pos, gripper=gripper),
            pd_ee_delta_pos=dict(arm=arm_pd_ee_delta_pos, gripper=gripper),
            pd_ee_delta_pose=dict(arm=arm_pd_ee_delta_pose, gripper=gripper),
            pd_ee_pose=dict(arm=arm_pd_ee_pose, gripper=gripper),
            pd_ee_target_delta_pose=dict(arm=arm_pd_ee_target_delta_pose, gripper=gripper),
        ))

    def set_control_mode(self, control_mode: str = None):
        mode = self._default_control_mode if control_mode is None else control_mode
        if mode not in self.supported_control_modes:
            raise ValueError(f"unknown control mode {mode!r} for {self.uid}; "
                             f"valid: {', '.join(self.supported_control_modes)}")
        super().set_control_mode(control_mode)

    def _after_init(self):
        self.tcp = self.robot.links_map[C.TCP_LINK]
        self.flange = self.robot.links_map[C.FLANGE_LINK]
        self.fingers = [self.robot.links_map[n] for n in ("left_finger", "right_finger")]
        self.ft_sensor = WristFTSensor(
            self.robot, gravity=self.scene.sim_config.scene_config.gravity,
            sample_rate_hz=self._control_freq, config=FTSensorConfig())

    def configure_ft_sensor(self, config: FTSensorConfig) -> None:
        """Replace the F/T sensor's noise model."""
        self.ft_sensor = WristFTSensor(self.robot, gravity=self.ft_sensor.gravity.cpu().tolist(),
                                       sample_rate_hz=self._control_freq, config=config)

    @property
    def tcp_pose(self):
        return self.tcp.pose

    def gripper_opening(self) -> torch.Tensor:
        """(N,) distance between the two pads' inner faces, m."""
        qpos = self.robot.get_qpos()
        idx = [self.robot.active_joints_map[n].active_index[0] for n in self.gripper_joint_names]
        return qpos[:, idx[0]] + qpos[:, idx[1]]

    def pad_contact_forces(self, object=None) -> torch.Tensor:
        """(N, 2, 3) contact force in newtons on the left and right pad: from ``object``, or from everything
        where None (the net force)."""
        if self.scene.gpu_sim_enabled:
            if object is None:
                return torch.stack([link.get_net_contact_forces() for link in self.fingers], 1)
            return torch.stack([self.scene.get_pairwise_contact_forces(link, object) for link in self.fingers], 1)
        # one CPU env: the contact list read once for both pads (ManiSkill's queries read it again per call)
        contacts = self.scene.px.get_contacts()
        pads = [link._bodies[0].entity for link in self.fingers]
        if object is None:
            impulses = [sapien_utils.compute_total_impulse(sapien_utils.get_cpu_actor_contacts(contacts, pad))
                        for pad in pads]
        else:
            target = object._bodies[0].entity
            impulses = [sapien_utils.get_pairwise_contact_impulse(contacts, pad, target) for pad in pads]
        return torch.as_tensor(np.stack(impulses), dtype=torch.float32, device=self.device)[None] / self.scene.timestep

    def is_grasping(self, object, min_force: float = 0.5, max_angle: float = 85.0) -> torch.Tensor:
        """Both pads press on ``object`` with at least ``min_force`` N, pushing it inwards (within ``max_angle``
        degrees of the pad's opening direction, its link's y axis, the left pad's +y and the right pad's -y).
        Both pads at once: the angle test as a cosine, the axis from the quaternion (no rotation matrices)."""
        force = self.pad_contact_forces(object)
        quaternion = torch.stack([link.pose.q for link in self.fingers], 1).to(force.dtype)  # (N, 2, 4) wxyz
        w, x, y, z = quaternion.unbind(-1)
        y_axis = torch.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], -1)
        opening = y_axis * torch.tensor([1.0, -1.0], dtype=force.dtype, device=force.device)[:, None]
        magnitude = torch.linalg.norm(force, dim=-1)
        inward = (opening * force).sum(-1) >= math.cos(math.radians(max_angle)) * magnitude
        return ((magnitude >= min_force) & inward).all(1)

    def is_static(self, threshold: float = 0.2) -> torch.Tensor:
        qvel = self.robot.get_qvel()[..., : len(self.arm_joint_names)]
        return torch.max(torch.abs(qvel), 1)[0] <= threshold
