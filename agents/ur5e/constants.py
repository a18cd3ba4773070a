"""UR5e constants: the one source of truth for the URDF, the tests and the analytic kinematics.

Kinematics are Universal Robots' published standard Denavit-Hartenberg parameters
of the UR5e ("DH parameters for calculations of kinematics and dynamics",
Universal Robots support article). Link masses and centres of mass are from
the same table; centres of mass are expressed in the DH frame of their link.
Joint position, velocity and torque limits are those of the UR5e data sheet
and of Universal Robots' ROS description (`ur_description/config/ur5e`).

The gripper is a parallel-jaw gripper of the Robotiq 2F-85 class: an 85 mm
stroke, 0.925 kg in all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

ARM_JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
ARM_LINK_NAMES: tuple[str, ...] = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)


@dataclass(frozen=True)
class DHRow:
    """One row of standard DH parameters: T = Rz(theta) Tz(d) Tx(a) Rx(alpha)."""

    d: float
    a: float
    alpha: float


DH: tuple[DHRow, ...] = (
    DHRow(d=0.1625, a=0.0, alpha=math.pi / 2),
    DHRow(d=0.0, a=-0.425, alpha=0.0),
    DHRow(d=0.0, a=-0.3922, alpha=0.0),
    DHRow(d=0.1333, a=0.0, alpha=math.pi / 2),
    DHRow(d=0.0997, a=0.0, alpha=-math.pi / 2),
    DHRow(d=0.0996, a=0.0, alpha=0.0),
)

# Masses (kg) of shoulder .. wrist 3, and their centres of mass in DH frame i.
LINK_MASSES: tuple[float, ...] = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
LINK_COMS: tuple[tuple[float, float, float], ...] = (
    (0.0, -0.02561, 0.00193),
    (0.2125, 0.0, 0.11336),
    (0.15, 0.0, 0.0265),
    (0.0, -0.0018, 0.01634),
    (0.0, 0.0018, 0.01634),
    (0.0, 0.0, -0.001159),
)
BASE_MASS = 4.0  # ur_description's base_link

# The elbow is mechanically limited to +-pi (self-collision of the forearm);
# every other joint turns +-2 pi.
JOINT_POSITION_LIMITS: tuple[tuple[float, float], ...] = (
    (-2 * math.pi, 2 * math.pi),
    (-2 * math.pi, 2 * math.pi),
    (-math.pi, math.pi),
    (-2 * math.pi, 2 * math.pi),
    (-2 * math.pi, 2 * math.pi),
    (-2 * math.pi, 2 * math.pi),
)
JOINT_VELOCITY_LIMITS: tuple[float, ...] = (math.pi,) * 6  # 180 deg/s on every joint
JOINT_TORQUE_LIMITS: tuple[float, ...] = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)

# Parallel-jaw gripper (Robotiq 2F-85 class), mounted on the tool flange.
GRIPPER_STROKE = 0.085  # m, full jaw opening
GRIPPER_FINGER_TRAVEL = GRIPPER_STROKE / 2  # m, per finger
GRIPPER_MASS = 0.925  # kg, housing + fingers
GRIPPER_FINGER_MASS = 0.08  # kg, each finger with its pad
GRIPPER_HOUSING_MASS = GRIPPER_MASS - 2 * GRIPPER_FINGER_MASS
GRIPPER_HOUSING_LENGTH = 0.10  # m, flange to finger base
GRIPPER_FINGER_LENGTH = 0.055  # m
GRIPPER_PAD_LENGTH = 0.035  # m, along the tool axis
GRIPPER_PAD_THICKNESS = 0.006  # m
GRIPPER_FINGER_SPEED = 0.15  # m/s
GRIPPER_MAX_FORCE = 235.0  # N, the 2F-85's top grip force
GRIPPER_JOINT_NAMES: tuple[str, ...] = ("left_finger_joint", "right_finger_joint")
GRIPPER_PAD_FRICTION = 2.0  # high-friction silicone pads
# TCP: centre of the pads, along the tool axis from the flange.
TCP_OFFSET = GRIPPER_HOUSING_LENGTH + GRIPPER_FINGER_LENGTH - GRIPPER_PAD_LENGTH / 2
CAMERA_MASS = 0.072  # kg, a RealSense D435

FLANGE_LINK = "flange"  # the wrist F/T sensor frame coincides with the tool flange
TCP_LINK = "tcp"
CAMERA_LINK = "camera_link"

# Keyframes (rad), gripper pointing down with its jaws along the base's y axis.
# "ready": TCP 0.45 m in front of the base, 0.30 m above its mounting plane;
# "rest": folded, TCP at 0.25 m / 0.45 m.
READY_QPOS: tuple[float, ...] = (2.8409, -1.7109, 1.8291, -1.6890, -1.5708, 1.2701)
REST_QPOS: tuple[float, ...] = (2.5792, -2.1704, 1.7115, -1.1119, -1.5708, 1.0084)
