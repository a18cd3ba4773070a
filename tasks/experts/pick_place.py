"""Scripted pick (UR5eGrasp-v1) and pick-and-place (UR5eDynamicOps-v1) experts, from privileged object state.

Cartesian waypoints under the ``pd_ee_delta_pose`` controller: turn the jaws
across the object's narrow side while moving above it, descend, close, lift;
then either hold (grasp), or carry above the goal, lower, open and rise
(pick-and-place, repeated for each sub-goal: where the released object lies
near the open jaws, they centre on it where it lies and close again, without
rising and coming down again). Each step commands a fraction
of the remaining error, clipped to the controller's range, so it is
closed-loop and recovers from pushes. Under an action delay it acts on the
TCP pose its command will meet (:mod:`.in_flight`), and waits the delay
out before counting the gripper's closing and opening time. When the
object is lost after the grasp (knocked out of the jaws, dropped), it opens
and grasps again. All state is batched over environments.

As a DAgger labeller (``follow_state=True``) someone else moves the arm, so
the approach phases are read from the state at every step instead of from
the expert's own timeline, which would wait at the approach height for an
alignment the learner's motion never gives: jaws open and away from the
object: above; inside the descent funnel over it: descend; jaws at the
grasp point, or the object already between closed jaws: close (then lift
and hold, as the expert's own phases go on).
"""

from __future__ import annotations

import math

import torch

from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

from ..tabletop import APPROACH_HEIGHT, GRASP_MIN_HEIGHT
from .in_flight import InFlight

LIFT = 0.12  # m above the grasp point
CLOSE_STEPS = 6
OPEN_STEPS = 4
PLACE_ABOVE_GRASP = 0.004  # m, the TCP releases this much above the height it grasped at
MAX_STEP = 0.025  # m per control step
# Each step commands this fraction of the remaining error. Below 1 so that the
# loop stays stable when actions reach the robot a control step or two late.
FEEDBACK_GAIN = 0.5
REACHED = 0.006  # m
LOST_STEPS = 3  # control steps without both pads on the object, after the grasp, before grasping again
# the descent funnel of a labeller that follows the state: the horizontal error it descends with, growing
# with the height above the grasp point (the expert's own descents start within REACHED, 0.1 m up)
FUNNEL_BASE, FUNNEL_SLOPE = 0.006, 0.1
FUNNEL_YAW = 0.2  # rad; the descent goes on turning the jaws, which must be within AT_OBJECT_YAW to close
CENTRE_REACH = 0.03  # m: a labeller that follows the state centres jaws this close to the object where they are,
# and sends jaws farther away up to the approach height first
AT_OBJECT_HEIGHT = 0.008  # m of height error within which the jaws are at the grasp point
AT_OBJECT_YAW = 0.05  # rad
# a released object whose grasp point is within CENTRE_REACH across and this in height of the TCP is grasped
# again where it lies, the open jaws first centred on it without rising: rising and coming down again would put
# the jaws around it twice, once to open and once to close, which a learner that sees both cannot tell apart
# (docs/experiments.md: the learners waited there drifting, or closed halfway up the rise)
REGRASP_HEIGHT = 0.03  # m


def gripper_yaw(tcp_quat: torch.Tensor) -> torch.Tensor:
    """Yaw of the jaws' closing axis (the TCP's y axis) about world z, 0 along world y."""
    y_axis = quaternion_to_matrix(tcp_quat)[..., :, 1]
    return torch.atan2(y_axis[..., 1], y_axis[..., 0]) - math.pi / 2


def wrap_angle(angle: torch.Tensor, period: float = 2 * math.pi) -> torch.Tensor:
    """``angle`` modulo ``period`` into [-period / 2, period / 2)."""
    return torch.remainder(angle + period / 2, period) - period / 2


def object_yaw(obj_quat: torch.Tensor) -> torch.Tensor:
    x_axis = quaternion_to_matrix(obj_quat)[..., :, 0]
    return torch.atan2(x_axis[..., 1], x_axis[..., 0])


ABOVE, DESCEND, CLOSE, LIFT_UP, HOLD, CARRY, LOWER, OPEN, RETREAT = range(9)
HOLDING_PHASES = (LIFT_UP, HOLD, CARRY, LOWER)
"""the phases in which the object must be in the jaws"""


class PickPlaceExpert:
    """Batched phase machine: above, descend, close, lift, then hold (``place=False``)
    or carry, lower, open, retreat and start over for the env's next goal."""

    def __init__(self, env, place: bool = True, follow_state: bool = False):
        self.env = env.unwrapped
        if self.env.agent.control_mode != "pd_ee_delta_pose":
            raise ValueError(f"{type(self).__name__} drives pd_ee_delta_pose, the env uses {self.env.agent.control_mode!r}")
        if place and not hasattr(self.env, "goal_position"):
            raise ValueError(f"{type(self.env).__name__} has no goal_position to place at")
        arm = self.env.agent.controller.controllers["arm"].config
        self.pos_scale, self.rot_scale = float(arm.pos_upper), float(arm.rot_upper)
        self.place, self.follow_state = place, follow_state
        self.in_flight = InFlight(self.env, self.pos_scale, self.rot_scale)
        n, device = self.env.num_envs, self.env.device
        self.lost = torch.zeros(n, dtype=torch.long, device=device)
        self.phase = torch.zeros(n, dtype=torch.long, device=device)
        self.timer = torch.zeros(n, dtype=torch.long, device=device)
        self.hold_target = torch.zeros(n, 3, device=device)
        self.grasp_height = torch.zeros(n, device=device)
        # the symmetric turns (multiples of the object's yaw period) added to its yaw to give the jaws' target yaw,
        # chosen once per approach: re-choosing them every step flips the command between +-full rate where the
        # jaws are half a period off, which is where a policy that a DAgger round labels can leave them
        self.yaw_turns = torch.full((n,), float("nan"), device=device)
        following = {ABOVE: DESCEND, DESCEND: CLOSE, CLOSE: LIFT_UP, LIFT_UP: CARRY if place else HOLD,
                     CARRY: LOWER, LOWER: OPEN, OPEN: RETREAT, RETREAT: ABOVE, HOLD: HOLD}
        self.next_phase = torch.tensor([following[p] for p in range(9)], device=device)

    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        idx = slice(None) if env_idx is None else env_idx
        self.phase[idx] = ABOVE
        self.timer[idx] = 0
        self.lost[idx] = 0
        self.yaw_turns[idx] = float("nan")

    def act(self) -> torch.Tensor:
        env = self.env
        tcp, obj = env.agent.tcp_pose, env.obj.pose
        shift, turn = self.in_flight.motion()
        tcp_p = tcp.p + shift  # where the TCP will be when this command executes
        self._regrasp_lost_objects()
        grasp_point = obj.p.clone()
        grasp_point[:, 2] = torch.clamp(obj.p[:, 2], min=GRASP_MIN_HEIGHT)
        jaws = gripper_yaw(tcp.q) + turn
        # the jaws may close at any of the object's symmetric yaws (every yaw_period; any yaw where it is 0)
        period = env.object_yaw_periods
        turning = period > 0
        step_of = torch.where(turning, period, torch.ones_like(period))
        unset = torch.isnan(self.yaw_turns)
        nearest = torch.round((jaws - object_yaw(obj.q)) / step_of)
        self.yaw_turns = torch.where(unset, nearest, self.yaw_turns)
        yaw_error = wrap_angle(object_yaw(obj.q) + step_of * self.yaw_turns - jaws)
        yaw_error = torch.where(turning, yaw_error, torch.zeros_like(yaw_error))
        if self.follow_state:
            self._approach_phase_from_state(tcp_p, grasp_point, yaw_error)
        phase = self.phase
        target = grasp_point.clone()
        target[phase == ABOVE, 2] += APPROACH_HEIGHT
        if self.follow_state:
            # a learner's jaws low beside the object: centre them at the height they are at, then descend; rising
            # to the approach height first would label states a centimetre off the object, from which centring
            # still grasps, with a 10 cm climb, and a learner taught that hovers above the object
            # (docs/experiments.md)
            beside = torch.linalg.norm(tcp_p[:, :2] - grasp_point[:, :2], dim=1) < CENTRE_REACH
            low = (phase == ABOVE) & beside & (tcp_p[:, 2] < target[:, 2])
            target[low, 2] = tcp_p[low, 2]
        holding = (phase == LIFT_UP) | (phase == HOLD) | (phase == RETREAT)
        target[holding] = self.hold_target[holding]
        still = (phase == CLOSE) | (phase == OPEN)
        target[still] = tcp_p[still]
        if self.place:
            goal = env.goal_position
            carry = phase == CARRY
            target[carry] = goal[carry]
            target[carry, 2] = self.grasp_height[carry] + LIFT
            lower = phase == LOWER
            target[lower] = goal[lower]
            target[lower, 2] = self.grasp_height[lower] + PLACE_ABOVE_GRASP
        error = target - tcp_p
        yaw_error = torch.where(phase <= DESCEND, yaw_error, torch.zeros_like(yaw_error))

        reached = torch.linalg.norm(error, dim=1) < REACHED
        aligned = yaw_error.abs() < 0.03
        self.timer += 1
        delay = self.in_flight.steps  # the gripper command reaches the gripper this many steps late
        advance = ((phase == ABOVE) & reached & aligned) | ((phase == DESCEND) & reached) \
            | ((phase == CLOSE) & (self.timer >= CLOSE_STEPS + delay)) | ((phase == LIFT_UP) & reached) \
            | ((phase == CARRY) & reached) | ((phase == LOWER) & reached) \
            | ((phase == OPEN) & (self.timer >= OPEN_STEPS + delay)) | ((phase == RETREAT) & reached)
        new_phase = torch.where(advance, self.next_phase[phase], phase)
        released = advance & (phase == OPEN)
        if self.place and bool(released.any()):
            offset = tcp_p - grasp_point
            in_reach = (torch.linalg.norm(offset[:, :2], dim=1) < CENTRE_REACH) & (offset[:, 2].abs() < REGRASP_HEIGHT)
            regrasp = released & in_reach & ~env.evaluate()["success"]  # (re-evaluating a state changes nothing)
            new_phase = torch.where(regrasp, torch.full_like(new_phase, DESCEND), new_phase)
        self.timer = torch.where(advance, torch.zeros_like(self.timer), self.timer)
        lifting = advance & (new_phase == LIFT_UP)
        # the lift is measured from the grasp point of the object resting on the table (where the expert's own
        # TCP closes, within REACHED), not from the TCP when lifting starts, which a learner may have raised already
        rest_height = env.object_half_heights.clamp(min=GRASP_MIN_HEIGHT)
        self.grasp_height = torch.where(lifting, rest_height, self.grasp_height)
        self.yaw_turns = torch.where(advance & (new_phase == ABOVE), torch.full_like(self.yaw_turns, float("nan")),
                                     self.yaw_turns)  # the next approach chooses its half turn afresh
        rising = advance & ((new_phase == LIFT_UP) | (new_phase == RETREAT))
        self.hold_target[rising] = tcp_p[rising] + torch.tensor([0.0, 0.0, LIFT], device=env.device)
        self.hold_target[lifting, 2] = rest_height[lifting] + LIFT
        self.phase = new_phase

        step = (FEEDBACK_GAIN * error).clamp(-MAX_STEP, MAX_STEP)
        action = torch.zeros(env.num_envs, 7, device=env.device)
        action[:, :3] = step / self.pos_scale
        # the rotation command turns about the TCP's z axis, which points down
        action[:, 5] = (-FEEDBACK_GAIN * yaw_error / self.rot_scale).clamp(-1, 1)
        closed = (phase >= CLOSE) & (phase <= LOWER)
        action[:, 6] = torch.where(closed, -1.0, 1.0)
        return action.clamp(-1, 1)

    def _approach_phase_from_state(self, tcp_p: torch.Tensor, grasp_point: torch.Tensor,
                                   yaw_error: torch.Tensor) -> None:
        """Sets ``self.phase`` of every env still approaching (above, descend) from the state."""
        approaching = self.phase <= DESCEND
        offset = tcp_p - grasp_point
        across, height = torch.linalg.norm(offset[:, :2], dim=1), offset[:, 2]
        in_funnel = (across < FUNNEL_BASE + FUNNEL_SLOPE * height.clamp(min=0)) & (yaw_error.abs() < FUNNEL_YAW) \
            & (height < APPROACH_HEIGHT + 0.02)
        at_object = (across < REACHED) & (height.abs() < AT_OBJECT_HEIGHT) & (yaw_error.abs() < AT_OBJECT_YAW)
        at_object |= self.env.agent.is_grasping(self.env.obj)  # the learner closed on it: the expert would too
        derived = torch.where(at_object, CLOSE, torch.where(in_funnel, DESCEND, ABOVE))
        closing = approaching & (derived == CLOSE)
        self.timer = torch.where(closing, torch.zeros_like(self.timer), self.timer)
        self.phase = torch.where(approaching, derived, self.phase)

    def _regrasp_lost_objects(self) -> None:
        """Back to ABOVE (the gripper opens) where the object has been out of the jaws for LOST_STEPS
        steps in a phase that needs it there."""
        needs_object = torch.isin(self.phase, torch.tensor(HOLDING_PHASES, device=self.phase.device))
        # the closing command arrives ``delay`` steps late: give the pads that long to reach the object
        settled = needs_object & ((self.phase != LIFT_UP) | (self.timer > self.in_flight.steps))
        missing = settled & ~self.env.agent.is_grasping(self.env.obj)
        self.lost = torch.where(missing, self.lost + 1, torch.zeros_like(self.lost))
        dropped = self.lost >= LOST_STEPS
        self.phase = torch.where(dropped, torch.full_like(self.phase, ABOVE), self.phase)
        self.yaw_turns = torch.where(dropped, torch.full_like(self.yaw_turns, float("nan")), self.yaw_turns)
        self.timer = torch.where(dropped, torch.zeros_like(self.timer), self.timer)
        self.lost = torch.where(dropped, torch.zeros_like(self.lost), self.lost)


class GraspExpert(PickPlaceExpert):
    """Pick the object up and hold it (UR5eGrasp-v1)."""

    def __init__(self, env, follow_state: bool = False):
        super().__init__(env, place=False, follow_state=follow_state)
