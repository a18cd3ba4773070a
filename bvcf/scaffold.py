"""A policy wrapped in its task's scaffold: the one way every learned method receives what the task tells it.

:class:`bvcf.tasks.scaffold.TaskScaffold` states what a task tells a policy beyond its observations (the hold
and the goal carry, privileged training labels). :class:`ScaffoldedPolicy` wraps any :class:`bvcf.policy_interface.Policy`
with it: in ``act`` it keeps the hold latch from the policy's own gripper commands, hands the latch state to the
policy in the observation (``hold_latched``, ``hold_position``, ``hold_steps``) and, while latched, commands the
arm's translation to the hold target and holds its rotation still; the gripper stays the policy's. In training
the same latch state is filled into the demonstration windows (:mod:`bvcf.data.dataset`), and
:func:`scaffold_batch` keeps the labels the scaffold offers, or, for a run without the scaffold, removes every
scaffold key. BVCF, static attention, DVS, Diffusion Policy and VLA fusion are all trained and run this way;
``--no-scaffold`` trains one without it (the Table 1 row that measures what the scaffold adds).
"""

from __future__ import annotations

from typing import Optional

import torch
from tensordict import TensorDict

from bvcf.policy_interface import Policy
from bvcf.tasks import task_class
from bvcf.tasks.scaffold import LABELS, TaskScaffold, hold_action, scaffold_of, step_latch

LATCH_KEYS = ("hold_latched", "hold_position", "hold_steps")
"""the observation keys of the hold latch's state (see :mod:`bvcf.tasks.scaffold`)"""


def task_scaffold(task: str) -> TaskScaffold:
    """The scaffold of a task id."""
    return scaffold_of(task_class(task))


def scaffold_batch(steps: TensorDict, scaffold: Optional[TaskScaffold]) -> TensorDict:
    """Demonstration steps with what ``scaffold`` offers and nothing more: its labels kept, the others removed;
    with no scaffold (``--no-scaffold``), every label and the latch state removed."""
    offered = () if scaffold is None else scaffold.labels
    drop = [key for key in LABELS if key not in offered and key in steps.keys()]
    if scaffold is None or not scaffold.hold:
        drop += [("observation", key) for key in LATCH_KEYS if key in steps["observation"].keys()]
    return steps.exclude(*drop) if drop else steps


class ScaffoldedPolicy(Policy):
    """``policy`` acting inside the task scaffold ``scaffold`` (see the module docstring). Attributes the wrapper
    does not have are the wrapped policy's (``config``, ``window``, ...); ``loss`` and training are the wrapped
    policy's own."""

    def __init__(self, policy: Policy, scaffold: TaskScaffold):
        super().__init__()
        self.policy = policy
        self.scaffold = scaffold
        self.required_keys = policy.required_keys
        self.window, self.padding, self.replan_every = policy.window, policy.padding, policy.replan_every
        self.supervised_steps = policy.supervised_steps
        self._latched: Optional[torch.Tensor] = None  # (B,) bool
        self._latch_point: Optional[torch.Tensor] = None  # (B, 3) m
        self._latch_steps: Optional[torch.Tensor] = None  # (B,) steps latched so far
        self._last_gripper: Optional[torch.Tensor] = None  # (B,) the previous gripper command

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(super().__getattr__("policy"), name)

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        self.policy.reset(env_ids)
        if self._latched is None or env_ids is None:
            self._latched = None
            return
        self._latched[env_ids] = False
        self._latch_point[env_ids] = 0.0
        self._latch_steps[env_ids] = 0
        self._last_gripper[env_ids] = 1.0

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        if not self.scaffold.hold:
            return self.policy.act(obs)
        b = obs.batch_size[0]
        if self._latched is None or self._latched.shape[0] != b:
            self._latched = torch.zeros(b, dtype=torch.bool, device=obs.device)
            self._latch_point = torch.zeros(b, 3, device=obs.device)
            self._latch_steps = torch.zeros(b, dtype=torch.long, device=obs.device)
            self._last_gripper = torch.ones(b, device=obs.device)
        tcp = obs["tcp_pose"].float()
        self._latched, self._latch_point, self._latch_steps = step_latch(
            self._latched, self._latch_point, self._latch_steps, self._last_gripper, tcp[:, :3])
        obs = obs.clone(False)
        obs["hold_latched"], obs["hold_position"], obs["hold_steps"] = (self._latched, self._latch_point,
                                                                        self._latch_steps)
        out = self.policy.act(obs)
        goal = obs["goal_position"].float() if self.scaffold.goal else None
        target = self.scaffold.hold_target(self._latch_point, self._latch_steps, tcp, goal)
        out["action"] = hold_action(out["action"], tcp, target, self._latched)
        out["hold_latched"] = self._latched.clone()
        self.policy.executed(out["action"])
        self._last_gripper = out["action"][:, 6].clone()
        return out

    def executed(self, action: torch.Tensor) -> None:
        self.policy.executed(action)

    def loss(self, batch: TensorDict) -> TensorDict:
        return self.policy.loss(batch)

    def fit_to_data(self, steps: TensorDict) -> None:
        self.policy.fit_to_data(steps)

    def after_optimizer_step(self, step: int) -> None:
        self.policy.after_optimizer_step(step)

    def compile_inference(self) -> bool:
        return self.policy.compile_inference()


def with_scaffold(policy: Policy, scaffold: Optional[TaskScaffold]) -> Policy:
    """``policy`` in ``scaffold`` (itself where there is none: a run without the scaffold, or a method that
    learns in the simulator or does not learn)."""
    return policy if scaffold is None else ScaffoldedPolicy(policy, scaffold)
