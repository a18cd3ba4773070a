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

Checkpoints have the format of :mod:`bvcf.train` (and are loaded the same
way); ``--resume`` goes on from the frames done, in a freshly reset env.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from tqdm import tqdm

from bvcf.envs import ACTION_DIM, ESTIMATE_SIZE, GOAL_SIZE, PROPRIO_SIZES, state_size
from bvcf.policy import Policy, register_policy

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


def train_ppo(config, run_dir: Path, identity: dict, policy_config: RLPPOConfig) -> dict:
    """PPO on ``config.task`` (a :class:`bvcf.train.TrainConfig`); returns what ``bvcf.train.train`` does."""
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers import SamplerWithoutReplacement
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from bvcf.envs import ManiSkillTorchRLEnv
    from bvcf.evaluate import evaluate_policy
    from bvcf.checkpoint import atomic_save, resume_checkpoint
    from bvcf.files import atomic_write_json
    from bvcf.train import plain_config

    c = policy_config
    torch.manual_seed(config.seed)
    checkpoint_path = run_dir / "checkpoint.pt"
    policy = RLPPOPolicy(c)
    loss_module = ClipPPOLoss(policy.actor, policy.value, clip_epsilon=c.clip, entropy_coeff=c.entropy,
                              critic_coeff=1.0, loss_critic_type="smooth_l1", normalize_advantage=True)
    advantage = GAE(gamma=c.gamma, lmbda=c.gae_lambda, value_network=policy.value, average_gae=False)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=c.lr)
    frames = 0
    if config.resume and checkpoint_path.exists():
        checkpoint = resume_checkpoint(checkpoint_path, identity)
        policy.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        torch.set_rng_state(checkpoint["rng"][0])
        frames = checkpoint["step"]
    env = ManiSkillTorchRLEnv(config.task, obs_mode="state", seed=rl_training_seed(config.seed, frames))
    remaining = c.total_frames - frames
    if config.stop_after_steps is not None:
        remaining = min(remaining, config.stop_after_steps - frames)
    writer = SummaryWriter(str(run_dir / "tb"))
    progress = tqdm(total=c.total_frames, initial=frames, desc=f"train rl_ppo {config.task}", unit="frame")
    if remaining > 0:
        collector = Collector(env, policy.actor, frames_per_batch=c.frames_per_batch,
                              total_frames=max(remaining, c.frames_per_batch), auto_register_policy_transforms=False)
        buffer = ReplayBuffer(storage=LazyTensorStorage(c.frames_per_batch), sampler=SamplerWithoutReplacement(),
                              batch_size=c.minibatch)
        for data in collector:
            for _ in range(c.epochs):
                with torch.no_grad():
                    advantage(data)
                buffer.extend(data.reshape(-1))
                for _ in range(max(1, c.frames_per_batch // c.minibatch)):
                    terms = loss_module(buffer.sample())
                    loss = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(loss_module.parameters(), 1.0)
                    optimizer.step()
            frames += data.numel()
            done = data["next", "done"]
            episodes = int(done.sum())
            successes = int((data["next", "success"] & done).sum())
            reward = float(data["next", "reward"].mean())
            for name, value in dict(reward=reward, loss_objective=float(terms["loss_objective"].detach()),
                                    loss_critic=float(terms["loss_critic"].detach()),
                                    loss_entropy=float(terms["loss_entropy"].detach())).items():
                writer.add_scalar(f"train/{name}", value, frames)
            if episodes:
                writer.add_scalar("train/episode_success_rate", successes / episodes, frames)
            progress.update(data.numel())
            progress.set_postfix(reward=f"{reward:.3f}", episodes=episodes, successes=successes)
            atomic_save(dict(identity=identity, model=policy.state_dict(), optimizer=optimizer.state_dict(),
                             step=frames, rng=[torch.get_rng_state()],
                             train_config=plain_config(config)), checkpoint_path)
            if frames >= c.total_frames or (config.stop_after_steps is not None and frames >= config.stop_after_steps):
                break
        collector.shutdown()
    progress.close()
    env.close()
    result: dict = dict(steps=frames, sample_budget=c.total_frames)
    if config.eval_episodes > 0 and frames >= c.total_frames:
        evaluation = evaluate_policy(policy, config.task, config.eval_episodes, config.eval_seed_start,
                                     config.camera_size, config.device, record_dir=run_dir / "recordings",
                                     meta=dict(method="rl_ppo", checkpoint=str(checkpoint_path)))
        writer.add_scalar("eval/success_rate", evaluation["success_rate"], frames)
        result.update(evaluation)
        print(f"rl_ppo on {config.task}: success {evaluation['successes']}/{evaluation['episodes']} "
              f"({evaluation['success_rate']:.0%}) after {frames} frames")
    atomic_write_json(run_dir / "result.json", result)
    writer.close()
    return dict(result, policy=policy)
