"""Scripted insertion expert for UR5ePegInsertion-v1, from privileged peg and hole poses.

Under ``pd_ee_delta_pose``: line the peg's tip up above the hole and turn it
to the hole's yaw, then descend slowly while correcting the tip's horizontal
error. The peg is held rigidly, so a TCP displacement moves the tip alike and
each step commands the tip's remaining error, clipped. Under an action delay
it acts on the tip pose its command will meet (:mod:`.in_flight`). Batched.

As a DAgger labeller (``follow_state=True``) the phase is read from the state
at every step: descend where the tip is in the descent funnel over the hole
(within FOLLOW_ALIGN and FOLLOW_YAW) or already in it, line up otherwise, at the
tip's own height between RIM_HOVER and the approach height above the rim; the
expert's own timeline would never leave lining up unless the learner lined
the peg up to its own tight tolerance. The funnel is wider than the hole's
clearance, so within RIM_BAND of the rim it descends only where the peg fits
(:func:`fits_hole`) and otherwise hovers RIM_HOVER above the rim while it
centres: a peg pressed on the rim is labelled to lift off and centre, not to
push on.
"""

from __future__ import annotations

import math

import torch

from ..peg_insertion import APPROACH_CLEARANCE, CLEARANCE, HOLE_DEPTH, INSERT_DEPTH, PEG_HALF_WIDTH
from .in_flight import InFlight
from .pick_place import FEEDBACK_GAIN, object_yaw, wrap_angle

ALIGN_TOLERANCE = 0.0008  # m of tip-to-axis error before descending
YAW_TOLERANCE = 0.02  # rad
MAX_STEP = 0.02  # m per control step in free space
DESCENT_STEP = 0.004  # m per control step once lined up
EXTRA_DEPTH = 0.006  # m below the success depth the descent aims for
FOLLOW_ALIGN = 0.002  # m, a labeller that follows the state descends within this tip-to-axis error ...
FOLLOW_YAW = 0.04  # rad ... and this yaw error
IN_HOLE = 0.003  # m of tip-to-axis error ...
IN_HOLE_DEPTH = 0.002  # ... and m below the rim within which the tip is in the hole (a pressed peg's face dips less)
RIM_BAND = 0.01  # m above the rim within which a following labeller descends only where the peg fits
RIM_HOVER = 0.005  # m above the rim where it centres a peg that does not fit yet


def fits_hole(across: torch.Tensor, yaw_error: torch.Tensor) -> torch.Tensor:
    """Whether a peg whose tip is ``across`` (m) from the hole's axis and turned ``yaw_error`` (rad) from a fitting
    yaw enters the hole: the offset and the turned square's growth (half width x yaw, to first order) within the
    clearance on a side."""
    return across + PEG_HALF_WIDTH * yaw_error.abs() < CLEARANCE / 2


class PegInsertionExpert:
    """Batched phase machine: 0 line up above the hole, 1 descend into it."""

    def __init__(self, env, follow_state: bool = False):
        self.env = env.unwrapped
        if self.env.agent.control_mode != "pd_ee_delta_pose":
            raise ValueError(f"PegInsertionExpert drives pd_ee_delta_pose, the env uses {self.env.agent.control_mode!r}")
        arm = self.env.agent.controller.controllers["arm"].config
        self.pos_scale, self.rot_scale = float(arm.pos_upper), float(arm.rot_upper)
        self.follow_state = follow_state
        self.in_flight = InFlight(self.env, self.pos_scale, self.rot_scale)
        self.phase = torch.zeros(self.env.num_envs, dtype=torch.long, device=self.env.device)
        self.target_yaw = torch.full((self.env.num_envs,), float("nan"), device=self.env.device)

    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        idx = slice(None) if env_idx is None else env_idx
        self.phase[idx] = 0
        self.target_yaw[idx] = float("nan")

    def act(self) -> torch.Tensor:
        env = self.env
        shift, turn = self.in_flight.motion()
        tip, hole = env.peg_tip() + shift, env.fixture.pose  # the peg moves with the TCP
        # The peg fits the hole at four yaws (every quarter turn). Pick the nearest once per episode:
        # re-picking each step chatters between two when the peg starts halfway.
        peg_yaw = object_yaw(env.peg.pose.q) + turn
        unset = torch.isnan(self.target_yaw)
        self.target_yaw[unset] = (peg_yaw + wrap_angle(object_yaw(hole.q) - peg_yaw, math.pi / 2))[unset]
        yaw_error = wrap_angle(self.target_yaw - peg_yaw)
        approach_height = torch.full_like(tip[:, 2], HOLE_DEPTH + APPROACH_CLEARANCE)
        may_descend = torch.ones_like(yaw_error, dtype=torch.bool)
        if self.follow_state:
            across = torch.linalg.norm(tip[:, :2] - hole.p[:, :2], dim=1)
            height = tip[:, 2] - HOLE_DEPTH  # above the rim
            funnel = (across < FOLLOW_ALIGN) & (yaw_error.abs() < FOLLOW_YAW) & (height < APPROACH_CLEARANCE + 0.01)
            in_hole = (across < IN_HOLE) & (height < -IN_HOLE_DEPTH)
            near_rim = height < RIM_BAND
            may_descend = in_hole | ~near_rim | fits_hole(across, yaw_error)
            self.phase = (funnel & may_descend | in_hole).long()
            # outside the funnel it lines up at its own height, between the hover point and the approach height:
            # the climb back to the approach height labelled a peg a few mm off the axis at the rim with a 2-3 cm
            # lift, which a learner that cannot tell 2 mm from 4 learns as lifting wherever it nears the rim
            line_up_height = HOLE_DEPTH + height.clamp(min=RIM_HOVER, max=APPROACH_CLEARANCE)
            approach_height = torch.where(funnel & near_rim, HOLE_DEPTH + RIM_HOVER, line_up_height)
        target = hole.p.clone()
        target[:, 2] = torch.where(self.phase == 0, approach_height,
                                   torch.full_like(target[:, 2], HOLE_DEPTH - INSERT_DEPTH - EXTRA_DEPTH))
        error = target - tip
        lined_up = (torch.linalg.norm(error[:, :2], dim=1) < ALIGN_TOLERANCE) & (yaw_error.abs() < YAW_TOLERANCE) \
            & (error[:, 2].abs() < 0.004) & may_descend
        self.phase = torch.where((self.phase == 0) & lined_up, torch.ones_like(self.phase), self.phase)

        step = (FEEDBACK_GAIN * error).clamp(-MAX_STEP, MAX_STEP)
        descending = self.phase == 1
        step[descending, 2] = (FEEDBACK_GAIN * error[descending, 2]).clamp(-DESCENT_STEP, DESCENT_STEP)
        action = torch.zeros(env.num_envs, 7, device=env.device)
        action[:, :3] = step / self.pos_scale
        action[:, 5] = (-FEEDBACK_GAIN * yaw_error / self.rot_scale).clamp(-1, 1)  # TCP z points down
        action[:, 6] = -1.0
        return action.clamp(-1, 1)
