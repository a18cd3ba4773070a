"""Traditional image-based visual servoing (IBVS), no learning.

Features (OpenCV, from the wrist camera's RGB-D): the target is segmented,
its largest connected region kept, and ``cv2.minAreaRect`` gives four
corner points; each point's depth Z is the region's median measured depth.
The target is, per task and phase, the object on the table (pixels more than
4 mm above the table plane, back-projected with the measured depth; the
gripper's own fingers, near the lens, left out), the hole's block (the same,
without the orange peg), or the green goal marker (colour segmentation in
HSV).

Control law (Chaumette and Hutchinson, "Visual servo control, Part I",
IEEE RAM 2006, eq. 3-5 and 11): for normalised point coordinates
s = (x, y) = ((u - c_x) / f_x, (v - c_y) / f_y) with depth Z, the interaction
matrix of one point is

    L = [[-1/Z, 0, x/Z, x y, -(1 + x^2), y],
         [0, -1/Z, y/Z, 1 + y^2, -x y, -x]],

stacked over the four points, and the camera twist is

    v_c = -lambda L^+ (s - s*)

with L evaluated at the current features and measured depths. The desired
features s* are where the four corners would be seen from the camera pose
that puts the TCP above the target (at ``servo_height``) with the jaws
across the rectangle's short side: the corners are back-projected with
their depth and projected into that pose (the camera's mount on the TCP is
read from the current extrinsics and TCP pose). The twist is carried to the
TCP, limited to ``max_speed`` / ``max_turn_rate``, and only translation and
the turn about the vertical are commanded (the gripper stays pointing
down).

Primitive around it: servo until the mean feature error is below
``converged`` (normalised units), then descend straight down to the
measured grasp height (or insertion depth), close, lift; for
UR5eDynamicOps-v1 then servo over the marker, lower, open, rise, repeat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
import torch
from tensordict import TensorDict

from bvcf.model.control import point_interaction_matrix
from bvcf.model.perception import normalize_pixels
from bvcf.model.perception import back_project, camera_to_world, pixel_grid
from bvcf.envs import ACTION_DIM
from bvcf.policy_interface import Policy, register_policy
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

SERVO, DESCEND, CLOSE, LIFT, CARRY, LOWER, OPEN, RISE, INSERTED = range(9)


@dataclass
class IBVSConfig:
    task: str = "UR5eGrasp-v1"
    """set by bvcf.train / the evaluation from the task"""
    gain: float = 4.0
    """lambda of v_c = -lambda L^+ (s - s*), 1/s"""
    max_speed: float = 0.25
    """m/s"""
    max_turn_rate: float = 1.5
    """rad/s"""
    servo_height: float = 0.12
    """m of the TCP above the target's top while servoing"""
    insert_servo_height: float = 0.07
    """the same above the hole's block: closer, for a finer view (the peg's tip stays ~3 cm above the rim)"""
    converged: float = 0.02
    """mean corner error (normalised image units) that ends servoing"""
    control_dt: float = 0.05
    pos_scale: float = 0.1
    rot_scale: float = 0.1
    lift: float = 0.12
    insert_speed: float = 0.05
    """m/s of the insertion's descent"""
    contact_force: float = 15.0
    """N at the wrist that ends the insertion"""


def ibvs_twist(points: np.ndarray, desired: np.ndarray, depth: np.ndarray, gain: float) -> np.ndarray:
    """v_c = -lambda L^+ (s - s*): (6,) camera twist (v, omega) in the camera frame, for (K, 2) normalised
    points, their desired values and (K,) depths."""
    jacobian = point_interaction_matrix(torch.from_numpy(points)[None], torch.from_numpy(depth)[None], rotation=True)
    error = (points - desired).reshape(-1)
    return -gain * np.linalg.pinv(jacobian[0].numpy()) @ error


def _normalise(pixels: np.ndarray, k: np.ndarray) -> np.ndarray:
    return normalize_pixels(torch.from_numpy(pixels)[None], torch.from_numpy(k)[None])[0].numpy()


def _to_world(pixels: np.ndarray, depth: np.ndarray, k: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """(P, 2) pixels with (P,) depths in m -> (P, 3) world points (eq. 6, then the extrinsics)."""
    camera = back_project(torch.from_numpy(pixels)[None], torch.from_numpy(depth)[None], torch.from_numpy(k)[None])
    return camera_to_world(camera, torch.from_numpy(extrinsic)[None])[0].numpy()


def _pose_matrix(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, position
    return m


def _quat_matrix(wxyz: np.ndarray) -> np.ndarray:
    return quaternion_to_matrix(torch.from_numpy(wxyz)).numpy()


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


@dataclass
class Target:
    corners_px: np.ndarray  # (4, 2)
    depth: float  # median measured depth, m
    top: float  # world height of the target's top, m
    centre: np.ndarray  # (3,) world
    yaw: float  # of the rectangle's long side, world, rad


def segment(rgb: np.ndarray, depth_mm: np.ndarray, k: np.ndarray, extrinsic: np.ndarray, kind: str) -> Optional[Target]:
    """The target region of one wrist image: ``object``, ``fixture`` or ``marker``."""
    depth = depth_mm.astype(np.float64) / 1000.0
    h, w = depth.shape
    pixels = pixel_grid(h, w, h, w).double().numpy()
    world = _to_world(pixels, depth.reshape(-1), k, extrinsic).reshape(h, w, 3)
    valid = depth > 0
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    if kind == "marker":
        mask = valid & (hsv[..., 0] > 45) & (hsv[..., 0] < 85) & (hsv[..., 1] > 120) & (hsv[..., 2] > 60)
    else:
        mask = valid & (world[..., 2] > 0.004) & (depth > 0.07)
        if kind == "fixture":  # the block, not the orange peg in the hand
            mask &= ~((hsv[..., 0] < 25) & (hsv[..., 1] > 120))
    if kind == "fixture":  # its top face (its sides would pull the rectangle towards the camera)
        mask &= world[..., 2] > 0.03
    region = _largest_region(mask)
    if region is None:
        return None
    return _rectangle_target(region, float(np.median(depth[region])), float(np.percentile(world[..., 2][region], 90)),
                             k, extrinsic)


def _largest_region(mask: np.ndarray, min_pixels: int = 6) -> Optional[np.ndarray]:
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return None
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == largest if stats[largest, cv2.CC_STAT_AREA] >= min_pixels else None


def _rectangle_target(region: np.ndarray, z: float, top: float, k, extrinsic) -> Target:
    """The region's minimum-area rectangle as a target at depth ``z``, its top at world height ``top``."""
    points = np.argwhere(region)[:, ::-1].astype(np.float32)  # (u, v)
    rect = cv2.minAreaRect(points)
    corners = cv2.boxPoints(rect).astype(np.float64) + 0.5
    world_corners = _to_world(corners, np.full(4, z), k, extrinsic)
    centre = world_corners.mean(0)
    sides = world_corners[[1, 3]] - world_corners[0]  # the two edges at corner 0
    lengths = np.linalg.norm(sides[:, :2], axis=1)
    longer = sides[int(np.argmax(lengths))]
    return Target(corners, z, top, centre, math.atan2(longer[1], longer[0]))


def desired_features(target: Target, k: np.ndarray, extrinsic: np.ndarray, tcp_pose: np.ndarray,
                     goal_position: np.ndarray, goal_yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """(4, 2) normalised s* and (4,) their depths: the target's corners seen with the TCP at ``goal_position``
    turned to ``goal_yaw`` (the camera's mount on the TCP read from the current poses)."""
    world_corners = _to_world(target.corners_px, np.full(4, target.depth), k, extrinsic)
    world_to_camera = np.vstack([extrinsic, [0, 0, 0, 1]])
    tcp_rotation = _quat_matrix(tcp_pose[3:7])
    world_tcp = _pose_matrix(tcp_pose[:3], tcp_rotation)
    tcp_camera = np.linalg.inv(world_tcp) @ np.linalg.inv(world_to_camera)  # the mount, constant
    current_yaw = math.atan2(tcp_rotation[1, 0], tcp_rotation[0, 0])
    goal_rotation = _rot_z(goal_yaw - current_yaw) @ tcp_rotation
    goal_camera = _pose_matrix(goal_position, goal_rotation) @ tcp_camera
    in_camera = (np.linalg.inv(goal_camera) @ np.c_[world_corners, np.ones(4)].T).T[:, :3]
    return in_camera[:, :2] / in_camera[:, 2:3], in_camera[:, 2]


def _wrap_quarter(angle: float, period: float) -> float:
    return (angle + period / 2) % period - period / 2


@register_policy("ibvs", IBVSConfig)
class IBVSPolicy(Policy):
    """Batched over envs by a loop; per env a phase machine around the IBVS law."""

    learns = "none"

    required_keys = ("rgb", "depth", "intrinsic", "extrinsic", "tcp_pose", "ft_wrench")

    def __init__(self, config: Optional[IBVSConfig] = None):
        super().__init__()
        self.config = config or IBVSConfig()
        self.kind_first = "fixture" if "PegInsertion" in self.config.task else "object"
        self.places = "DynamicOps" in self.config.task
        self.inserts = "PegInsertion" in self.config.task
        self.state: list[dict] = []

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        if env_ids is None:
            self.state = []
        else:
            for i in env_ids.tolist():
                if i < len(self.state):
                    self.state[i] = self._fresh()

    def _fresh(self) -> dict:
        return dict(phase=SERVO, timer=0, goal=None, grasp_z=None, jaw_yaw=None)

    def _servo(self, st: dict, target: Target, k, extrinsic, tcp, yaw_period: float, clearance: float,
               offset: np.ndarray) -> tuple[np.ndarray, float, float]:
        c = self.config
        goal = np.array([target.centre[0] + offset[0], target.centre[1] + offset[1], target.top + clearance])
        rotation = _quat_matrix(tcp[3:7])
        jaw_yaw = math.atan2(rotation[1, 1], rotation[0, 1])  # the closing axis (TCP y) in world
        # jaws across the short side: the closing axis along the short side = perpendicular to the long one;
        # chosen once per approach, since a near-square region's long side can flip between frames
        if st.get("jaw_yaw") is None:
            st["jaw_yaw"] = jaw_yaw + _wrap_quarter(target.yaw + math.pi / 2 - jaw_yaw, yaw_period)
        turn = _wrap_quarter(st["jaw_yaw"] - jaw_yaw, 2 * math.pi)
        tcp_yaw = math.atan2(rotation[1, 0], rotation[0, 0])
        points = _normalise(target.corners_px, k)
        desired, _ = desired_features(target, k, extrinsic, tcp, goal, tcp_yaw + turn)
        twist = ibvs_twist(points, desired, np.full(4, target.depth), c.gain)
        camera_to_world = extrinsic[:, :3].T
        v_camera, w_world = camera_to_world @ twist[:3], camera_to_world @ twist[3:]
        camera_position = -camera_to_world @ extrinsic[:, 3]
        v_tcp = v_camera + np.cross(w_world, tcp[:3] - camera_position)  # the TCP rides on the camera's twist
        error = float(np.abs(points - desired).mean())
        return v_tcp, float(w_world[2]), error

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        c = self.config
        b = obs.batch_size[0]
        while len(self.state) < b:
            self.state.append(self._fresh())
        actions = np.zeros((b, ACTION_DIM))
        errors = np.full(b, np.nan)
        for i in range(b):
            st = self.state[i]
            rgb = obs["rgb"][i].cpu().numpy()
            depth = obs["depth"][i, ..., 0].cpu().numpy()
            k = obs["intrinsic"][i].double().cpu().numpy()
            extrinsic = obs["extrinsic"][i].double().cpu().numpy()
            tcp = obs["tcp_pose"][i].double().cpu().numpy()
            velocity, turn = np.zeros(3), 0.0
            close = st["phase"] in (CLOSE, LIFT, CARRY, LOWER) or self.inserts  # the peg stays in hand
            phase = st["phase"]
            if phase in (SERVO, CARRY):
                kind = "marker" if phase == CARRY else self.kind_first
                target = segment(rgb, depth, k, extrinsic, kind)
                if target is None:  # nothing seen: rise to see more of the table
                    velocity[2] = c.max_speed / 2
                else:
                    clearance = (c.insert_servo_height if self.inserts else c.servo_height) if phase == SERVO else c.lift
                    period = math.pi / 2 if self.inserts else math.pi
                    offset = np.zeros(2)  # the peg hangs on the TCP's axis (it slips only along it)
                    v, w, errors[i] = self._servo(st, target, k, extrinsic, tcp, period, clearance, offset)
                    velocity, turn = v, (w if phase == SERVO else 0.0)
                    if errors[i] < c.converged:
                        if phase == SERVO:
                            grasp = max(target.top / 2, 0.012) if not self.inserts else None
                            goal = target.centre.copy()
                            st.update(phase=DESCEND, goal=goal, grasp_z=grasp, top=target.top, start_z=tcp[2])
                        else:
                            st.update(phase=LOWER, goal=target.centre.copy())
            elif phase == DESCEND and self.inserts:
                # insert: straight down at a steady speed until the wrist feels the hole's bottom (or the rim)
                force = float(np.linalg.norm(obs["ft_wrench"][i, :3].cpu().numpy()))
                velocity = self._toward(tcp, np.array([st["goal"][0], st["goal"][1], tcp[2]]))
                velocity[2] = -c.insert_speed
                if force > c.contact_force or tcp[2] < st["start_z"] - c.insert_servo_height - 0.08:
                    st.update(phase=INSERTED)
            elif phase == DESCEND:
                z = st["grasp_z"]
                velocity = self._toward(tcp, np.array([st["goal"][0], st["goal"][1], z]))
                if abs(tcp[2] - z) < 0.004:
                    st.update(phase=CLOSE, timer=0)
            elif phase == CLOSE:
                st["timer"] += 1
                if st["timer"] >= 6:
                    st.update(phase=LIFT, lift_to=tcp[2] + c.lift)
            elif phase == LIFT:
                velocity = self._toward(tcp, np.array([tcp[0], tcp[1], st["lift_to"]]))
                if abs(tcp[2] - st["lift_to"]) < 0.006 and self.places:
                    st.update(phase=CARRY)
            elif phase == LOWER:
                z = st["grasp_z"] + 0.004
                velocity = self._toward(tcp, np.array([st["goal"][0], st["goal"][1], z]))
                if abs(tcp[2] - z) < 0.005:
                    st.update(phase=OPEN, timer=0)
            elif phase == OPEN:
                st["timer"] += 1
                if st["timer"] >= 4 and self.places:
                    st.update(phase=RISE, rise_to=tcp[2] + c.lift)
            elif phase == RISE:
                velocity = self._toward(tcp, np.array([tcp[0], tcp[1], st["rise_to"]]))
                if abs(tcp[2] - st["rise_to"]) < 0.006:
                    st.update(phase=SERVO, jaw_yaw=None)
            speed = np.linalg.norm(velocity)
            if speed > c.max_speed:
                velocity = velocity * c.max_speed / speed
            turn = float(np.clip(turn, -c.max_turn_rate, c.max_turn_rate))
            actions[i, :3] = velocity * c.control_dt / c.pos_scale
            actions[i, 5] = -turn * c.control_dt / c.rot_scale  # the TCP's z axis points down
            actions[i, 6] = -1.0 if close else 1.0
        action = torch.as_tensor(np.clip(actions, -1, 1), dtype=torch.float32, device=obs.device)
        return TensorDict(action=action, feature_error=torch.as_tensor(errors, dtype=torch.float32),
                          batch_size=obs.batch_size)

    def _toward(self, tcp: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The primitives' straight-line motion: half the remaining error per step, as a velocity."""
        return 0.5 * (goal - tcp[:3]) / self.config.control_dt
