"""The task scaffold: what a task tells every learned policy beyond its observations, the same for every method.

Some facts about a task are neither an observation nor a reward: when closing the gripper begins a hold and
what holding means (rise to a hold point and stay still; carry to the goal and lower over it), where the TCP
must bring the body it works with, and which privileged quantities of the recorded demonstrations may supervise
an auxiliary head during training. A :class:`TaskScaffold` states them for one task, read from the task
class's attributes (``ends_holding``, ``hold_lift``, ``goal_position``, ``visual_target_actor``,
``visual_held_actor``, ``visual_yaw_actors``); :mod:`bvcf.scaffold` wraps any policy with it, and
:mod:`bvcf.data.dataset` fills the same quantities into the training windows, so that BVCF and every baseline
receive them alike (robomimic gives every method the same controller in the same way).

The hold: a policy is *latched* from the step after it commanded the gripper closed until it commands it open;
the latch point is the TCP position at the first latched step (:func:`step_latch`, one rule for ``act`` and
for training windows, :func:`hold_latch`). While latched the scaffold commands the arm's translation, a servo
to :meth:`TaskScaffold.hold_target`, and holds the rotation still; the gripper stays the policy's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import torch

HOLD_WAIT_STEPS = 6
"""control steps the hold waits at the latch point before it rises: the gripper's closing time"""
PLACE_RADIUS = 0.01
"""m: within this horizontal distance of the goal the carry lowers to the place height"""
HOLD_SERVO_GAIN = 0.3
"""fraction of the remaining error the hold servo commands per control step: with d steps of actuation delay a
servo x_{k+1} = x_k + g e_{k-d} is stable for g < 2 sin(pi / (2 (2 d + 1))), 0.62 at d = 2, and its poles are
real only for g <= d^d / (d + 1)^(d + 1) (1/4 at d = 1, 4/27 at d = 2). At 0.3 they are real without delay
and complex under it (0.50 +- 0.22j at d = 1, 0.73 +- 0.36j at d = 2): stable, with a small overshoot of the
lift at ``moderate`` and ``strong``. Every cell was trained with this value; changing it changes the task for
every method at once"""
ACTION_POSITION_SCALE = 0.1
"""m per unit of the normalised translation action (the UR5e's ``pd_ee_delta_pose`` controller bound)"""
LABELS = ("target_position", "target_yaw_error")
"""the privileged training labels a scaffold may offer: ``target_position`` (m, world: where the TCP must bring
the task's working point: the object, or, for a held body, the TCP position that puts it on the target) and
``target_yaw_error`` (rad the held body must turn about the vertical, modulo its symmetry)"""


@dataclass(frozen=True)
class TaskScaffold:
    """What one task tells a policy beyond its observations.

    Args:
        task: the task id.
        hold: closing the gripper begins a hold that the scaffold commands (a task that ends holding an object
            still, or carries it to a goal).
        goal: the task gives ``goal_position`` (m, world), an input of every policy, and the hold carries there.
        hold_lift: m the hold point rises above the latch point after the wait (and the carry's height).
        labels: the privileged training labels of :data:`LABELS` that the task's demonstrations provide.
        yaw_period: rad, the held body's symmetry about the vertical: it fits the target at every turn of this
            period, and ``target_yaw_error`` is modulo it (0 where the scaffold offers no yaw label).
    """

    task: str
    hold: bool = False
    goal: bool = False
    hold_lift: float = 0.0
    labels: tuple[str, ...] = ()
    yaw_period: float = 0.0

    def __post_init__(self):
        unknown = set(self.labels) - set(LABELS)
        if unknown:
            raise ValueError(f"unknown scaffold labels {sorted(unknown)}; valid: {', '.join(LABELS)}")
        if not 0.0 <= self.hold_lift <= 0.3:
            raise ValueError(f"hold_lift must be in [0, 0.3] m, got {self.hold_lift}")
        if ("target_yaw_error" in self.labels) != (self.yaw_period > 0) or not 0 <= self.yaw_period <= 2 * math.pi:
            raise ValueError(f"yaw_period must be in (0, 2 pi] with the target_yaw_error label and 0 without it, "
                             f"got {self.yaw_period} with labels {self.labels}")

    @property
    def parts(self) -> tuple[str, ...]:
        """The parts this task's scaffold provides, by name (for messages and the checkpoint identity)."""
        return tuple(name for name, on in (("hold", self.hold), ("goal", self.goal)) if on) + self.labels

    def restricted(self, parts) -> "TaskScaffold":
        """This scaffold with only ``parts`` of it; a part the task does not provide is a ValueError naming what
        it offers. A goal carry needs the hold it is part of."""
        parts = tuple(parts)
        missing = [part for part in parts if part not in self.parts]
        if missing:
            offered = ", ".join(self.parts) or "nothing"
            raise ValueError(f"{self.task} provides no {', '.join(missing)} in its scaffold (it offers: {offered})")
        if "goal" in parts and "hold" not in parts:
            raise ValueError(f"{self.task}: the goal carry is part of the hold; give hold with goal")
        hold = "hold" in parts
        return replace(self, hold=hold, goal="goal" in parts, hold_lift=self.hold_lift if hold else 0.0,
                       labels=tuple(label for label in self.labels if label in parts),
                       yaw_period=self.yaw_period if "target_yaw_error" in parts else 0.0)

    def hold_target(self, latch_point: torch.Tensor, hold_steps: torch.Tensor, tcp: torch.Tensor,
                    goal: Optional[torch.Tensor] = None) -> torch.Tensor:
        """(B, 3) m, world: where a latched arm servoes. The latch point for :data:`HOLD_WAIT_STEPS` (the jaws
        closing), then ``hold_lift`` above it; with a goal, the goal's horizontal position at that height, and
        the latch point's height (the place height) once the TCP is within :data:`PLACE_RADIUS` of it."""
        waited = (hold_steps.reshape(-1, 1) >= HOLD_WAIT_STEPS).to(latch_point.dtype)
        lifted = latch_point + latch_point.new_tensor([0.0, 0.0, self.hold_lift])
        if not self.goal:
            return latch_point + waited * (lifted - latch_point)
        if goal is None:
            raise ValueError(f"{self.task}: the hold carries to goal_position, which the observation lacks")
        goal = goal.to(latch_point.dtype)
        over = torch.linalg.norm(tcp[:, :2] - goal[:, :2], dim=-1, keepdim=True) <= PLACE_RADIUS
        height = torch.where(over, latch_point[:, 2:], lifted[:, 2:])
        carry = torch.cat([goal[:, :2], height], -1)
        return latch_point + waited * (carry - latch_point)


def hold_action(action: torch.Tensor, tcp: torch.Tensor, target: torch.Tensor, latched: torch.Tensor) -> torch.Tensor:
    """(B, 7) normalised actions with the latched rows' translation replaced by the hold servo's step to
    ``target`` and their rotation by none; the gripper command is kept."""
    step = (HOLD_SERVO_GAIN * (target - tcp[:, :3]) / ACTION_POSITION_SCALE).clamp(-1, 1).to(action.dtype)
    held = torch.cat([step, torch.zeros_like(action[:, 3:6]), action[:, 6:]], -1)
    return torch.where(latched.reshape(-1, 1), held, action)


def scaffold_of(task_cls: type) -> TaskScaffold:
    """The scaffold a task class states (see the module docstring for the attributes it reads)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    task = next((env_id for env_id, spec in REGISTERED_ENVS.items() if spec.cls is task_cls), task_cls.__name__)
    goal = hasattr(task_cls, "goal_position")
    hold = bool(getattr(task_cls, "ends_holding", False)) or goal
    labels = (("target_position",) if task_cls.visual_target_actor is not None else ()) + \
        (("target_yaw_error",) if task_cls.visual_yaw_actors is not None else ())
    return TaskScaffold(task=task, hold=hold, goal=goal, hold_lift=float(getattr(task_cls, "hold_lift", 0.0)) if hold
                        else 0.0, labels=labels,
                        yaw_period=float(task_cls.visual_yaw_period) if "target_yaw_error" in labels else 0.0)


def step_latch(latched: torch.Tensor, points: torch.Tensor, counts: torch.Tensor, previous_gripper: torch.Tensor,
               tcp_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step for a batch: (B,) latched, (B, 3) points, (B,) steps latched, (B,) the gripper commands given
    at the previous step (-1 closes), (B, 3) TCP positions now -> the new (latched, points, counts); points
    and counts are zero where not latched, the count is 1 at the first latched step."""
    now = previous_gripper < 0
    onset = now & ~latched
    points = torch.where(onset[:, None], tcp_positions, torch.where(now[:, None], points, torch.zeros_like(points)))
    counts = torch.where(now, counts + 1, torch.zeros_like(counts))
    return now, points, counts


def hold_latch(gripper_commands: torch.Tensor,
               tcp_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`step_latch` over one episode: gripper commands (T,) executed at each step and TCP positions
    (T, 3) seen at each step -> (latched (T,) bool, latch point (T, 3), steps latched (T,))."""
    latched = torch.zeros(1, dtype=torch.bool)
    point = torch.zeros(1, 3, dtype=tcp_positions.dtype)
    count = torch.zeros(1, dtype=torch.long)
    previous = torch.ones(1, dtype=gripper_commands.dtype)
    flags, points, counts = [], [], []
    for t in range(len(gripper_commands)):
        latched, point, count = step_latch(latched, point, count, previous, tcp_positions[t: t + 1])
        flags.append(latched)
        points.append(point)
        counts.append(count)
        previous = gripper_commands[t: t + 1]
    if not flags:
        return (torch.zeros(0, dtype=torch.bool), torch.zeros(0, 3, dtype=tcp_positions.dtype),
                torch.zeros(0, dtype=torch.long))
    return torch.cat(flags), torch.cat(points), torch.cat(counts)

