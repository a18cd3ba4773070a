"""The RL-only baseline's trainer: torchrl PPO in the simulator (``python -m bvcf.train --method rl_ppo``).

The policy (:class:`bvcf.baselines.rl_ppo.RLPPOPolicy`) learns from the task's normalised dense reward with
torchrl's ``MultiSyncCollector`` (a worker process per env), ``GAE`` and ``ClipPPOLoss``,
within a budget of simulator frames; checkpoints are in the format of :mod:`bvcf.train`, and ``--resume``
continues from the frames done. Env ``i`` of a run draws the seeds ``start + i``, ``start + i + num_envs``,
... (:func:`bvcf.baselines.rl_ppo.rl_training_seed`), so no two envs meet one episode.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from bvcf.baselines.rl_ppo import RLPPOConfig, RLPPOPolicy, rl_training_seed
from bvcf.checkpoint import CHECKPOINT_NAME, RESULT_NAME, TrainingClock, atomic_save, plain_config, resume_checkpoint
from bvcf.curves import point_episodes
from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.files import atomic_write_json
from bvcf.rollout import evaluate_policy


def rl_env(task: str, seed: int, seed_stride: int, task_options: dict | None = None) -> ManiSkillTorchRLEnv:
    """One training env: the state, no rendering; ``task_options``: gym.make kwargs of a narrowed setting."""
    return ManiSkillTorchRLEnv(task, obs_mode="state", seed=seed, seed_stride=seed_stride, **(task_options or {}))


def worker_env(task: str, seed: int, seed_stride: int, task_options: dict | None = None) -> ManiSkillTorchRLEnv:
    """A collector worker's env (:func:`rl_env`); it also seeds the worker's exploration noise from its first
    episode seed, since every spawned process starts from torch's one default seed."""
    torch.manual_seed(seed)
    return rl_env(task, seed, seed_stride, task_options)


def training_collector(policy: RLPPOPolicy, task: str, num_envs: int, first_seed: int, frames_per_batch: int,
                       total_frames: int, task_options: dict | None = None):
    """The collector of ``num_envs`` envs: one here, or one worker process each (torchrl
    ``MultiSyncCollector``) that steps its env and the policy's copy; its batches are ``[num_envs, 1, T]``.

    A worker per env, not one ``ParallelEnv`` stepped from here: ManiSkill's CPU step is a few milliseconds of
    Python, and exchanging every step's tensors with the workers made collection slower than one env alone."""
    from torchrl.collectors import Collector, MultiSyncCollector

    if num_envs == 1:
        return Collector(rl_env(task, first_seed, 1, task_options), policy.actor, frames_per_batch=frames_per_batch,
                         total_frames=total_frames, auto_register_policy_transforms=False)
    return MultiSyncCollector([partial(worker_env, task, first_seed + i, num_envs, task_options)
                               for i in range(num_envs)], policy.actor, frames_per_batch=frames_per_batch,
                              total_frames=total_frames, cat_results="stack", auto_register_policy_transforms=False)


def crossed_multiple(before: int, after: int, every: int) -> bool:
    """Whether going from ``before`` to ``after`` frames passes a multiple of ``every`` (0: never)."""
    return every > 0 and after // every > before // every


class ReturnScale:
    """Rewards divided by the running standard deviation of the discounted return (gymnasium's
    ``NormalizeReward``), per env, the return reset at each episode's end."""

    def __init__(self, gamma: float, state: dict | None = None):
        self.gamma = gamma
        self.returns = None
        self.count, self.mean, self.var = (state or {}).get("count", 0.0), (state or {}).get("mean", 0.0), \
            (state or {}).get("var", 1.0)

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        """``reward``, ``done``: (*envs, time, 1), as a collector's batch holds them; returns the scaled
        rewards."""
        steps, finished = reward.movedim(-2, 0), done.movedim(-2, 0)
        if self.returns is None or self.returns.shape != steps.shape[1:]:
            self.returns = torch.zeros(steps.shape[1:])
        seen = []
        for t in range(steps.shape[0]):
            self.returns = self.gamma * self.returns + steps[t]
            seen.append(self.returns.clone())
            self.returns = self.returns * (~finished[t]).float()
        values = torch.stack(seen).double()
        n, mean, var = values.numel(), float(values.mean()), float(values.var(unbiased=False))
        total = self.count + n
        delta = mean - self.mean
        self.var = (self.var * self.count + var * n + delta**2 * self.count * n / total) / total
        self.mean += delta * n / total
        self.count = total
        return reward / (self.var**0.5 + 1e-8)

    def state(self) -> dict:
        return dict(count=self.count, mean=self.mean, var=self.var)


def train_ppo(config, run_dir: Path, identity: dict, policy_config: RLPPOConfig,
              task_options: dict | None = None) -> dict:
    """PPO on ``config.task`` (a :class:`bvcf.train.TrainConfig`), in the narrowed setting ``task_options`` where
    one is given; returns what ``bvcf.train.train`` does. With ``config.rl_eval_every``, the policy is evaluated
    on :func:`bvcf.curves.point_episodes` validation seeds after the update that passes each multiple of that
    many frames, the points of its learning curve (``eval/success_rate`` against frames)."""
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers import SamplerWithoutReplacement
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    c = policy_config
    torch.manual_seed(config.seed)
    checkpoint_path = run_dir / CHECKPOINT_NAME
    policy = RLPPOPolicy(c)
    loss_module = ClipPPOLoss(policy.actor, policy.value, clip_epsilon=c.clip, entropy_coeff=c.entropy,
                              critic_coeff=1.0, loss_critic_type="smooth_l1", normalize_advantage=True)
    advantage = GAE(gamma=c.gamma, lmbda=c.gae_lambda, value_network=policy.value, average_gae=False)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=c.lr)
    frames, resumed, scale_state = 0, None, None
    if config.resume and checkpoint_path.exists():
        checkpoint = resume_checkpoint(checkpoint_path, identity)
        policy.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        torch.set_rng_state(checkpoint["rng"][0])
        frames = checkpoint["step"]
        scale_state = checkpoint.get("return_scale")
        resumed = checkpoint
    clock = TrainingClock(resumed)
    return_scale = ReturnScale(c.gamma, scale_state) if c.normalize_rewards else None
    remaining = c.total_frames - frames
    if config.stop_after_steps is not None:
        remaining = min(remaining, config.stop_after_steps - frames)
    writer = SummaryWriter(str(run_dir / "tb"))
    progress = tqdm(total=c.total_frames, initial=frames, desc=f"train rl_ppo {config.task}", unit="frame")
    if remaining > 0:
        collector = training_collector(policy, config.task, c.num_envs, rl_training_seed(config.seed, frames),
                                       c.frames_per_batch, max(remaining, c.frames_per_batch), task_options)
        buffer = ReplayBuffer(storage=LazyTensorStorage(c.frames_per_batch), sampler=SamplerWithoutReplacement(),
                              batch_size=c.minibatch)
        for data in collector:
            raw_reward = data["next", "reward"].clone()
            if return_scale is not None:
                data["next", "reward"] = return_scale(raw_reward, data["next", "done"])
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
            policy.update_normalization(data)  # after the update: a batch is learnt with the statistics it met
            collector.update_policy_weights_()  # the workers' copies: weights and normalisation statistics
            before, frames = frames, frames + data.numel()
            done = data["next", "done"]
            episodes = int(done.sum())
            successes = int((data["next", "success"] & done).sum())
            reward = float(raw_reward.mean())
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
                             return_scale=return_scale.state() if return_scale is not None else None,
                             train_wall_s=clock.seconds(),
                             train_config=plain_config(config)), checkpoint_path)
            if crossed_multiple(before, frames, config.rl_eval_every) and frames < c.total_frames:
                point = evaluate_policy(policy, config.task, point_episodes(config.eval_episodes),
                                        config.eval_seed_start, config.camera_size, config.device, progress=False,
                                        task_options=task_options, workers=config.workers)
                writer.add_scalar("eval/success_rate", point["success_rate"], frames)
                progress.write(f"frame {frames}: validation success {point['successes']}/{point['episodes']}")
            if frames >= c.total_frames or (config.stop_after_steps is not None and frames >= config.stop_after_steps):
                break
        collector.shutdown()
    progress.close()
    result: dict = dict(finished=frames >= c.total_frames, steps=frames, sample_budget=c.total_frames,
                        train_wall_s=round(clock.seconds(), 1), collect_wall_s=0.0)
    if config.eval_episodes > 0 and frames >= c.total_frames:
        evaluation = evaluate_policy(policy, config.task, config.eval_episodes, config.eval_seed_start,
                                     config.camera_size, config.device, record_dir=run_dir / "recordings",
                                     meta=dict(method="rl_ppo", checkpoint=str(checkpoint_path)),
                                     task_options=task_options, workers=config.workers)
        writer.add_scalar("eval/success_rate", evaluation["success_rate"], frames)
        result.update(evaluation)
        print(f"rl_ppo on {config.task}: success {evaluation['successes']}/{evaluation['episodes']} "
              f"({evaluation['success_rate']:.0%}) after {frames} frames")
    atomic_write_json(run_dir / RESULT_NAME, result)
    writer.close()
    return dict(result, policy=policy)
