"""Wrist force/torque sensor model at the UR5e tool flange.

The wrench is the one the tool side (gripper, camera, anything held or
touched) exerts on the flange, expressed in the flange frame (z along the
tool axis): ``[fx, fy, fz, tx, ty, tz]`` in N and N m, torque about the
flange origin. It comes from PhysX's incoming joint force of the flange link,
which carries every force on the links beyond the flange (gravity, inertia,
contacts), so it works the same on the CPU and on ``physx_cuda``, batched over
environments.

Gravity compensation subtracts the static load of the tool-side links
themselves (their masses at their current centres of mass), as a real sensor
is tared with its tool mounted: with nothing held and no contact the
compensated reading is about zero, and a held object reads as its weight.
Links whose gravity the simulator has switched off (ManiSkill does that for
the arm when it balances passive forces) contribute no gravity load and are
not compensated either.

Like a real sensor sampled fast and decimated, the reading at the control
rate is the mean of the wrench over the simulation sub-steps since the last
reading (the task calls :meth:`WristFTSensor.accumulate` after each sub-step),
so the PD controller's within-step jerks average out.

On top of the ideal wrench the model adds a constant bias, zero-mean Gaussian
noise and a first-order low-pass filter, all configurable.

The reading is sensor state, as it is on a real sensor: a read with no
simulation sub-step since the last one (the observation taken again without
stepping, right after a reset, after ``set_state_dict``) returns the last
reading, since there is no new sample. A reset env reads the bias alone (the
sensor starts each episode tared, with no sample yet); :meth:`state` and
:meth:`set_state` carry the reading and the filter's memory with the
simulation state (the tasks put them in ``get_state_dict``), so restoring a
state restores the observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import torch

from mani_skill.utils.structs import Articulation, Link

from .constants import FLANGE_LINK


@dataclass
class FTSensorConfig:
    """Noise model of the wrist F/T sensor."""

    force_noise_std: float = 0.0
    """N, standard deviation of the white noise on each force axis"""
    torque_noise_std: float = 0.0
    """N m, standard deviation of the white noise on each torque axis"""
    bias: Sequence[float] = field(default_factory=lambda: (0.0,) * 6)
    """constant offset added to [fx, fy, fz, tx, ty, tz]"""
    lowpass_cutoff_hz: Optional[float] = None
    """cut-off of a first-order low-pass filter at the sensor rate; None for no filter"""
    gravity_compensation: bool = True

    def __post_init__(self):
        for name in ("force_noise_std", "torque_noise_std"):
            if getattr(self, name) < 0:
                raise ValueError(f"FTSensorConfig.{name} must be >= 0, got {getattr(self, name)}")
        if len(self.bias) != 6:
            raise ValueError(f"FTSensorConfig.bias needs 6 values [fx, fy, fz, tx, ty, tz], got {len(self.bias)}")
        if self.lowpass_cutoff_hz is not None and self.lowpass_cutoff_hz <= 0:
            raise ValueError(f"FTSensorConfig.lowpass_cutoff_hz must be > 0 or None, got {self.lowpass_cutoff_hz}")


def _subtree(robot: Articulation, root: Link) -> list[Link]:
    """The link ``root`` and every link below it."""
    below = [root]
    for link in robot.get_links():
        parent = link.joint.parent_link
        while parent is not None:
            if parent.name == root.name:
                below.append(link)
                break
            parent = parent.joint.parent_link
    return below


def _rotate(quat_wxyz: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """R(q) v for batched unit quaternions (w, x, y, z)."""
    w, xyz = quat_wxyz[..., :1], quat_wxyz[..., 1:]
    xyz, w = xyz.expand_as(vec), w.expand(*vec.shape[:-1], 1)
    t = 2.0 * torch.cross(xyz, vec, dim=-1)
    return vec + w * t + torch.cross(xyz, t, dim=-1)


def _rotate_inverse(quat_wxyz: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """R(q)^T v for batched unit quaternions (w, x, y, z)."""
    conjugate = torch.cat([quat_wxyz[..., :1], -quat_wxyz[..., 1:]], dim=-1)
    return _rotate(conjugate, vec)


class WristFTSensor:
    """Batched 6-D wrench at the flange of a robot articulation.

    Args:
        robot: the articulation (CPU or GPU simulation).
        gravity: the scene's gravity vector, m/s^2.
        sample_rate_hz: how often :meth:`read` is called (the control rate),
            used by the low-pass filter.
        config: the noise model.
        flange_link: name of the sensor link; its frame is the sensor frame.
    """

    def __init__(self, robot: Articulation, gravity: Sequence[float], sample_rate_hz: float,
                 config: Optional[FTSensorConfig] = None, flange_link: str = FLANGE_LINK):
        self.robot = robot
        self.config = config or FTSensorConfig()
        self.flange = robot.links_map[flange_link]
        self.device = robot.device
        self._tool_links = _subtree(robot, self.flange)
        self._flange_index = int(torch.as_tensor(self.flange.index).flatten()[0])
        joint_in_child = self.flange.joint._objs[0].get_pose_in_child()
        joint_q = torch.tensor(joint_in_child.q, dtype=torch.float32, device=self.device)
        joint_p = torch.tensor(joint_in_child.p, dtype=torch.float32, device=self.device)
        # PhysX gives the spatial force the parent (the wrist) exerts on the flange link, in the joint's child
        # frame; in the flange link's frame it is (R f, R tau + p x R f), and the tool exerts the opposite on
        # the sensor: one constant linear map, wrench = incoming @ self._to_flange
        rotation = _rotate(joint_q, torch.eye(3, device=self.device)).T  # columns: R e_i
        lever = torch.linalg.cross(joint_p.expand(3, 3), rotation.T, dim=-1).T  # columns: p x R e_i
        to_flange = torch.zeros(6, 6, device=self.device)
        to_flange[:3, :3], to_flange[3:, :3], to_flange[3:, 3:] = rotation, lever, rotation
        self._to_flange = -to_flange.T
        loaded = [link for link in self._tool_links if not bool(torch.as_tensor(link.disable_gravity).flatten()[0])]
        self._loaded_links = loaded
        self._loaded_masses = torch.tensor([float(link.mass.flatten()[0]) for link in loaded], device=self.device)
        self.gravity = torch.as_tensor(gravity, dtype=torch.float32, device=self.device)
        self.sample_rate_hz = sample_rate_hz
        self._filtered: Optional[torch.Tensor] = None
        self._reading: Optional[torch.Tensor] = None
        self._sum: Optional[torch.Tensor] = None
        self._count = 0
        self._bias = torch.as_tensor(self.config.bias, dtype=torch.float32, device=self.device)
        self._noise_std = torch.tensor([self.config.force_noise_std] * 3 + [self.config.torque_noise_std] * 3,
                                       device=self.device)
        self._noisy = bool((self._noise_std > 0).any())

    @property
    def tool_mass(self) -> float:
        """Total mass (kg) of the links beyond the flange, including the flange link."""
        return float(sum(float(link.mass.flatten()[0]) for link in self._tool_links))

    def tool_gravity_wrench(self) -> torch.Tensor:
        """(N, 6) static wrench the tool-side links' own weight puts on the flange, in the flange frame."""
        pose = self.flange.pose
        n = pose.raw_pose.shape[0]
        wrench = torch.zeros(n, 6, device=self.device)
        for link, mass in zip(self._loaded_links, self._loaded_masses):
            com_world = (link.pose * link.cmass_local_pose).p
            lever = _rotate_inverse(pose.q, com_world - pose.p)
            force = _rotate_inverse(pose.q, (mass * self.gravity).expand(n, 3))
            wrench[:, :3] += force
            wrench[:, 3:] += torch.cross(lever, force, dim=-1)
        return wrench

    def _incoming_force(self) -> torch.Tensor:
        """(N, 6) PhysX's spatial force of the wrist on the flange link, in the joint's child frame."""
        return self.robot.get_link_incoming_joint_forces()[:, self._flange_index].to(self.device).float()

    def _wrench_of(self, incoming: torch.Tensor) -> torch.Tensor:
        """The wrench the tool exerts on the flange, in the flange frame, from PhysX's incoming joint force (a
        linear map, so it may be applied to a mean of forces), gravity-compensated if configured."""
        wrench = incoming @ self._to_flange
        if self.config.gravity_compensation and self._loaded_links:
            wrench = wrench - self.tool_gravity_wrench()
        return wrench

    def ideal_wrench(self) -> torch.Tensor:
        """(N, 6) noise-free wrench on the flange in the flange frame, gravity-compensated if configured."""
        return self._wrench_of(self._incoming_force())

    def accumulate(self) -> None:
        """Add the current incoming joint force to the running mean of this control step. (The gravity
        compensation is applied once, to the mean, at the pose of the reading: the tool turns by well under a
        degree within a control step, and computing it at every sub-step cost as much as the rest of the
        sensor.)"""
        incoming = self._incoming_force()
        self._sum = incoming if self._sum is None else self._sum + incoming
        self._count += 1

    def _control_step_mean(self) -> torch.Tensor:
        if self._count == 0:
            return self.ideal_wrench()
        mean = self._sum / self._count
        self._sum, self._count = None, 0
        return self._wrench_of(mean)

    def reset(self, env_idx: Optional[torch.Tensor] = None) -> None:
        """Start the given environments (all if None) afresh: the reading is the bias alone, the low-pass
        filter forgets its memory, and the sub-steps summed so far are dropped."""
        n = self.flange.pose.raw_pose.shape[0]
        if self._reading is None or self._reading.shape[0] != n:
            self._reading = self._bias.expand(n, 6).clone()
            self._filtered = None
        idx = slice(None) if env_idx is None else env_idx
        self._reading[idx] = self._bias
        if self._filtered is not None:
            self._filtered[idx] = float("nan")
        self._sum, self._count = None, 0

    def state(self) -> dict[str, torch.Tensor]:
        """The sensor's state: ``reading`` (N, 6), the last reading, and ``filter`` (N, 6), the low-pass
        filter's memory (NaN where it has none)."""
        n = self.flange.pose.raw_pose.shape[0]
        reading = self._bias.expand(n, 6).clone() if self._reading is None else self._reading.clone()
        memory = torch.full_like(reading, float("nan")) if self._filtered is None else self._filtered.clone()
        return dict(reading=reading, filter=memory)

    def set_state(self, state: dict, env_idx: Optional[torch.Tensor] = None) -> None:
        """Restore what :meth:`state` returned (for the given environments, all if None). With ``env_idx`` the
        state has a row per environment, or a row per environment set (as ManiSkill's reset to given states)."""
        if self._reading is None:
            self.reset(None)
        idx = slice(None) if env_idx is None else env_idx
        reading = torch.as_tensor(state["reading"], dtype=torch.float32, device=self.device).reshape(-1, 6)
        memory = torch.as_tensor(state["filter"], dtype=torch.float32, device=self.device).reshape(-1, 6)
        rows = idx if reading.shape[0] == self._reading.shape[0] else slice(None)
        self._reading[idx] = reading[rows]
        if self.config.lowpass_cutoff_hz is not None:
            if self._filtered is None:
                self._filtered = torch.full_like(self._reading, float("nan"))
            self._filtered[idx] = memory[rows]
        self._sum, self._count = None, 0

    def read(self, generators: Optional[Sequence[torch.Generator]] = None) -> torch.Tensor:
        """(N, 6) sensor reading: ideal wrench + bias + noise, then low-pass filtered.

        ``generators``: one per environment, so each env's noise follows its own seed. Without a simulation
        sub-step since the last read, the last reading (see the module docstring)."""
        if self._count == 0 and self._reading is not None:
            return self._reading.clone()
        wrench = self._control_step_mean() + self._bias
        if self._noisy:
            if generators is None:
                noise = torch.randn(wrench.shape, device=self.device)
            else:
                noise = torch.stack([torch.randn(wrench.shape[1:], generator=g) for g in generators])
            wrench = wrench + noise.to(self.device) * self._noise_std
        cutoff = self.config.lowpass_cutoff_hz
        if cutoff is None:
            self._reading = wrench
            return wrench.clone()
        alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff / self.sample_rate_hz)
        if self._filtered is None or self._filtered.shape != wrench.shape:
            self._filtered = wrench.clone()
        else:  # an env without memory (NaN: just reset) starts from this reading
            memory = torch.where(torch.isnan(self._filtered[:, :1]), wrench, self._filtered)
            self._filtered = memory + alpha * (wrench - memory)
        self._reading = self._filtered.clone()
        return self._filtered.clone()
