"""RL-only control: PPO on proprioception, wrist F/T and a noisy object-pose estimate (no images).

PPO (Schulman et al., 2017) from torchrl, as in its ``sota-implementations/ppo``:
a ``Collector`` gathers ``frames_per_batch`` steps of the task in the
simulator (``bvcf.envs.ManiSkillTorchRLEnv(obs_mode="state")``: no
rendering) with the task's normalised dense reward, ``GAE`` computes the
advantages, and ``ClipPPOLoss`` (clipped surrogate, value loss, entropy
bonus) is minimised over ``epochs`` passes of minibatches. The actor is a
tanh-Gaussian over the normalised ``pd_ee_delta_pose`` action; it acts with
the distribution's mode. The observation is the arm's joint positions and
velocities, the TCP pose, the wrist wrench (scaled by 1/10) and
``object_estimate`` (the target's pose with 5 mm of noise on its position),
plus the goal position where the task has one. It learns from the simulator,
not from demonstrations; ``total_frames`` is its sample budget.

Its trainer is :mod:`bvcf.train_ppo`: checkpoints have the format of
:mod:`bvcf.train` (and are loaded the same way); ``--resume`` goes on from
the frames done, in a freshly reset env.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn

from bvcf.envs import ACTION_DIM, ESTIMATE_SIZE, GOAL_SIZE, PROPRIO_SIZES, state_size
from bvcf.policy_interface import Policy, register_policy

RL_SEED_BASE = 1_000_000
"""training episodes' seeds start here (x the run's seed + 1), far from the evaluation's"""


def rl_training_seed(run_seed: int, frames: int) -> int:
    """Seed of the first training episode of a (resumed) run: one episode is at least one frame, so the
    episodes of a run stay below the next run seed's range for any budget under RL_SEED_BASE frames."""
    return RL_SEED_BASE * (run_seed + 1) + frames


STATE_KEYS = ("qpos", "qvel", "tcp_pose", "ft_wrench", "object_estimate")
FORCE_SCALE = 0.1  # N -> the order of the other inputs


@dataclass
class RLPPOConfig:
    goal: bool = False
    """the task has a goal_position (UR5eDynamicOps-v1); set by bvcf.train"""
    hidden: int = 256
    total_frames: int = 100_000
    frames_per_batch: int = 2_000
    epochs: int = 8
    minibatch: int = 250
    lr: float = 3e-4
    gamma: float = 0.98
    gae_lambda: float = 0.95
    clip: float = 0.2
    entropy: float = 1e-3


def _mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                         nn.Linear(hidden, outputs))


class StateVector(nn.Module):
    def forward(self, qpos, qvel, tcp_pose, ft_wrench, object_estimate, goal_position=None):
        parts = [qpos, qvel, tcp_pose, FORCE_SCALE * ft_wrench, object_estimate]
        if goal_position is not None:
            parts.append(goal_position)
        return torch.cat([p.float() for p in parts], -1)


@register_policy("rl_ppo", RLPPOConfig)
class RLPPOPolicy(Policy):
    learns = "online"

    def __init__(self, config: Optional[RLPPOConfig] = None):
        super().__init__()
        from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

        self.config = c = config or RLPPOConfig()
        keys = list(self.required_keys)
        dim = state_size(PROPRIO_SIZES) + ESTIMATE_SIZE + (GOAL_SIZE if c.goal else 0)
        self.state = TensorDictModule(StateVector(), in_keys=keys, out_keys=["observation"])
        self.actor_net = nn.Sequential(_mlp(dim, c.hidden, 2 * ACTION_DIM), NormalParamExtractor())
        self.critic_net = _mlp(dim, c.hidden, 1)
        self.actor = ProbabilisticActor(
            TensorDictSequential(self.state, TensorDictModule(self.actor_net, in_keys=["observation"],
                                                              out_keys=["loc", "scale"])),
            in_keys=["loc", "scale"], distribution_class=TanhNormal,
            distribution_kwargs=dict(low=-1.0, high=1.0), return_log_prob=True)
        self.value = TensorDictSequential(self.state, ValueOperator(self.critic_net, in_keys=["observation"]))

    @property
    def required_keys(self) -> tuple[str, ...]:
        return STATE_KEYS + (("goal_position",) if self.config.goal else ())

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        """Nothing to forget: the policy is a function of the current state."""

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        state = self.state(obs.select(*self.required_keys).clone(False))["observation"]
        loc, _ = self.actor_net(state)
        return TensorDict(action=torch.tanh(loc), batch_size=obs.batch_size)
