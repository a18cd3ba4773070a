"""UR5e agent (ManiSkill uid ``ur5e``), its constants, URDF builder and wrist F/T sensor."""

from .agent import UR5e, WRIST_CAMERA_UID
from .ft_sensor import FTSensorConfig, WristFTSensor
from .kinematics import forward_kinematics

__all__ = ["UR5e", "WRIST_CAMERA_UID", "FTSensorConfig", "WristFTSensor", "forward_kinematics"]
