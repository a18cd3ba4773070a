"""RL-only control: PPO on the state (no images), the recipe of ManiSkill's PPO baseline adapted to the CPU.

PPO (Schulman et al., 2017) from torchrl, as in its ``sota-implementations/ppo``:
a ``Collector`` gathers ``frames_per_batch`` steps of the task in the
simulator (``bvcf.envs.ManiSkillTorchRLEnv(obs_mode="state")``: no
rendering), ``num_envs`` envs side by side (torchrl ``MultiSyncCollector``, a
worker process each: ManiSkill's CPU simulation holds one scene per process), with the
task's normalised dense reward, ``GAE`` computes the advantages, and
``ClipPPOLoss`` (clipped surrogate, value loss, entropy bonus) is minimised
over ``epochs`` passes of minibatches. As ManiSkill's PPO does, it reads the
state: the arm's joint positions and velocities, the TCP pose, the wrist
wrench and, with ``privileged`` (the default), the task's true target pose
(``target_pose``: privileged information no vision-based method gets, stated
beside its row), else ``object_estimate`` (5 mm of noise on the position),
plus the goal position where the task has one. Observations are normalised by
running statistics kept in the policy (updated after each batch's update, so a
batch is learnt from with the statistics it was collected with, and frozen
when acting), and rewards by the running standard deviation of the discounted
return (as gymnasium's ``NormalizeReward``). The actor is a tanh-Gaussian over
the normalised ``pd_ee_delta_pose`` action; it acts with the distribution's
mode. It learns from the simulator, not from demonstrations; ``total_frames``
is its sample budget.

Its trainer is :mod:`bvcf.train_ppo`: checkpoints have the format of
:mod:`bvcf.train` (and are loaded the same way); ``--resume`` goes on from
the frames done, in freshly reset envs.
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


PROPRIO_KEYS = ("qpos", "qvel", "tcp_pose", "ft_wrench")
FORCE_SCALE = 0.1  # N -> the order of the other inputs (before the running normalisation)


@dataclass
class RLPPOConfig:
    goal: bool = False
    """the task has a goal_position (UR5eDynamicOps-v1); set by bvcf.train"""
    hidden: int = 256
    total_frames: int = 1_000_000
    frames_per_batch: int = 2_000
    num_envs: int = 2
    """envs collecting side by side, one process each (1: in the training process)"""
    privileged: bool = True
    """read the true target pose (the state, as ManiSkill's PPO baseline); False: the 5 mm-noise estimate"""
    normalize_observations: bool = True
    normalize_rewards: bool = True
    epochs: int = 8
    minibatch: int = 250
    lr: float = 3e-4
    gamma: float = 0.8
    """the discount; ManiSkill's PPO baseline's (its dense rewards lead the arm step by step, so a short horizon
    keeps the value easy to learn)"""
    gae_lambda: float = 0.9
    """GAE's lambda, ManiSkill's PPO baseline's"""
    clip: float = 0.2
    entropy: float = 1e-3


def _mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                         nn.Linear(hidden, outputs))


class RunningNorm(nn.Module):
    """(x - mean) / std per feature from every sample :meth:`update` has seen (parallel Welford), clipped to
    +-``clip``; the statistics are buffers, so a checkpoint carries them. ``enabled=False``: the identity."""

    def __init__(self, dim: int, enabled: bool = True, clip: float = 10.0):
        super().__init__()
        self.enabled, self.clip = enabled, clip
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, x.shape[-1]).double()
        n, mean, var = x.shape[0], x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        self.var.copy_((self.var * self.count + var * n + delta**2 * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled or self.count == 0:
            return x
        return ((x - self.mean.to(x.dtype)) / (self.var.to(x.dtype) + 1e-8).sqrt()).clamp(-self.clip, self.clip)


class StateVector(nn.Module):
    """The state keys (``target`` is the true target pose or its estimate) concatenated, then normalised."""

    def __init__(self, norm: RunningNorm):
        super().__init__()
        self.norm = norm

    def raw(self, qpos, qvel, tcp_pose, ft_wrench, target, goal_position=None) -> torch.Tensor:
        parts = [qpos, qvel, tcp_pose, FORCE_SCALE * ft_wrench, target]
        if goal_position is not None:
            parts.append(goal_position)
        return torch.cat([p.float() for p in parts], -1)

    def forward(self, *keys) -> torch.Tensor:
        return self.norm(self.raw(*keys))


@register_policy("rl_ppo", RLPPOConfig)
class RLPPOPolicy(Policy):
    learns = "online"

    def __init__(self, config: Optional[RLPPOConfig] = None):
        super().__init__()
        from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

        self.config = c = config or RLPPOConfig()
        keys = list(self.required_keys)
        dim = state_size(PROPRIO_SIZES) + ESTIMATE_SIZE + (GOAL_SIZE if c.goal else 0)
        self.state_vector = StateVector(RunningNorm(dim, enabled=c.normalize_observations))
        self.state = TensorDictModule(self.state_vector, in_keys=keys, out_keys=["observation"])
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
        target = "target_pose" if self.config.privileged else "object_estimate"
        return PROPRIO_KEYS + (target,) + (("goal_position",) if self.config.goal else ())

    @torch.no_grad()
    def update_normalization(self, data: TensorDict) -> None:
        """Fold the observations of a collected batch into the running statistics."""
        keys = [data[key] for key in self.required_keys]
        self.state_vector.norm.update(self.state_vector.raw(*keys))

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        """Nothing to forget: the policy is a function of the current state."""

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        state = self.state(obs.select(*self.required_keys).clone(False))["observation"]
        loc, _ = self.actor_net(state)
        return TensorDict(action=torch.tanh(loc), batch_size=obs.batch_size)
