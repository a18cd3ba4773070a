"""Diffusion Policy (Chi et al., RSS 2023): a conditional denoiser over action chunks.

As in the reference implementation (real-stanford/diffusion_policy, the
CNN-based variant):

- observations: the last ``obs_horizon`` = 2 steps of the wrist RGB-D
  (a ResNet-18 with GroupNorm and a spatial soft-argmax, randomly
  initialised, the same for both steps) and the arm's state (joint
  positions, TCP pose), concatenated into the global condition;
- the denoiser: a 1-D temporal U-Net over the ``pred_horizon`` = 16 action
  chunk (down dims 64-128-256, kernel 5, GroupNorm, Mish), each residual block
  conditioned by FiLM (per-channel scale and bias) on the diffusion step's
  sinusoidal embedding and the observation condition;
- the noise schedule from ``diffusers``: DDPM with 100 steps and the
  squared-cosine schedule to train (epsilon prediction), DDIM to sample
  (``inference_steps``, 10 by default);
- actions normalised to [-1, 1] per dimension by the demonstrations' range
  (``fit_to_data``), samples clipped there, so every action stays inside
  what was demonstrated and inside the controller's bounds;
- receding horizon: of each sampled chunk, the ``action_horizon`` = 8
  actions from the current step on are executed, then it samples again;
- an exponential moving average of the weights is what acts; training
  updates it after every optimizer step with the reference's warm-up,
  decay 1 - (1 + step)^-``ema_power`` up to ``ema_decay``;
- AdamW (lr 1e-4, betas 0.95 / 0.999, weight decay 1e-6) over batches of 64
  chunks, each chunk one sample of an epoch (``DiffusionPolicy.training_defaults``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import ClassVar, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from bvcf.data.normalization import ObservationNormalizer
from bvcf.model.perception import WHITE_BALANCE, VisualPerception
from bvcf.envs import ACTION_DIM, policy_inputs
from bvcf.policy_interface import Policy, register_policy

from bvcf.layers import (ROBOT_STATE_KEYS, ChunkQueue, TargetLabelHead, YawLabelHead, conv_encoder, label_losses,
                         resnet18_encoder, robot_state, robot_state_size)
from bvcf.tasks.scaffold import LABELS


SAMPLER_SEED = 0
"""the seed each episode's sampler noise starts from (one generator per env, reseeded at its reset)"""


@dataclass
class DiffusionPolicyConfig:
    obs_horizon: int = 2
    action_horizon: int = 8
    pred_horizon: int = 16
    encoder: str = "resnet18"
    """the image encoder: ``resnet18`` (Chi et al.'s, :func:`bvcf.layers.resnet18_encoder`) or ``small`` (four
    convolutions, :func:`bvcf.layers.conv_encoder`)"""
    encoder_width: int = 64
    """``resnet18``: its first stage's channels, a multiple of 16 (64 is ResNet-18's)"""
    channels: int = 32
    """``small``: its width (features: 2 x channels per step)"""
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    step_embed_dim: int = 64
    train_steps: int = 100
    """DDPM diffusion steps"""
    inference_steps: int = 10
    """DDIM steps when acting"""
    ema_decay: float = 0.9999
    """the EMA's largest decay"""
    ema_power: Optional[float] = 0.75
    """the EMA's warm-up: decay 1 - (1 + step)^-power after optimizer step ``step`` (0 the first), capped at
    ``ema_decay`` (the reference's inv_gamma 1, power 0.75); None: ``ema_decay`` from the first step"""
    goal: bool = False
    """the task gives ``goal_position``, an input of every observation step (set by bvcf.train)"""
    yaw_period: float = 0.0
    """rad, the period of the scaffold's ``target_yaw_error`` label, learned by an auxiliary head (set by
    bvcf.train; 0: none)"""
    white_balance: bool = WHITE_BALANCE
    """the wrist RGB goes in white-balanced (:func:`bvcf.model.perception.gray_world`)"""

    added_fields: ClassVar[dict] = dict(white_balance=False, encoder="small", ema_power=None)
    """fields added after checkpoints were written, with the value those checkpoints were trained with"""


class SinusoidalStepEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=t.device) * -scale)
        angles = t.float()[:, None] * freqs[None]
        return torch.cat([angles.sin(), angles.cos()], -1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int = 8):
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias between them (FiLM)."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int):
        super().__init__()
        self.first, self.second = Conv1dBlock(cin, cout, kernel), Conv1dBlock(cout, cout, kernel)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        return self.second(scale * self.first(x) + bias) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """(B, horizon, action_dim) noisy actions, (B,) diffusion steps, (B, cond) -> (B, horizon, action_dim) noise."""

    def __init__(self, action_dim: int, cond_dim: int, down_dims=(64, 128, 256), kernel: int = 5, step_dim: int = 64):
        super().__init__()
        self.step_encoder = nn.Sequential(SinusoidalStepEmbedding(step_dim), nn.Linear(step_dim, 4 * step_dim),
                                          nn.Mish(), nn.Linear(4 * step_dim, step_dim))
        cond = step_dim + cond_dim
        dims = [action_dim, *down_dims]
        self.down = nn.ModuleList()
        for k, (cin, cout) in enumerate(zip(dims[:-1], dims[1:])):
            last = k == len(down_dims) - 1
            self.down.append(nn.ModuleList([FiLMResidualBlock(cin, cout, cond, kernel),
                                            FiLMResidualBlock(cout, cout, cond, kernel),
                                            nn.Identity() if last else nn.Conv1d(cout, cout, 3, 2, 1)]))
        self.mid = nn.ModuleList([FiLMResidualBlock(down_dims[-1], down_dims[-1], cond, kernel) for _ in range(2)])
        self.up = nn.ModuleList()
        for cin, cout in reversed(list(zip(down_dims[:-1], down_dims[1:]))):
            self.up.append(nn.ModuleList([FiLMResidualBlock(2 * cout, cin, cond, kernel),
                                          FiLMResidualBlock(cin, cin, cond, kernel),
                                          nn.ConvTranspose1d(cin, cin, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel), nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, sample: torch.Tensor, step: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        cond = torch.cat([self.step_encoder(step), global_cond], -1)
        x = sample.transpose(1, 2)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, cond)
        for first, second, upsample in self.up:
            x = second(first(torch.cat([x, skips.pop()], 1), cond), cond)
            x = upsample(x)
        return self.final(x).transpose(1, 2)


IMAGE_ENCODERS = ("resnet18", "small")
RESNET_FEATURES = 64
"""the ResNet-18 encoder's features per step (the reference's robomimic ``feature_dimension``)"""
RESNET_REDUCTION = 32
"""how many times smaller the ResNet-18's last feature map is than its image, per side"""


class ObservationEncoder(nn.Module):
    """(B, obs_horizon) observations -> (B, cond_dim): per step, image features and the robot's state
    (:func:`bvcf.layers.robot_state`, the goal included where the task gives one); ``white_balance``: the
    RGB goes in through :func:`bvcf.model.perception.gray_world`."""

    def __init__(self, config: "DiffusionPolicyConfig"):
        super().__init__()
        c = config
        self.goal = c.goal
        self.white_balance = c.white_balance
        self.encoder_kind = c.encoder
        if c.encoder == "resnet18":
            self.image, image_dim = resnet18_encoder(c.encoder_width, feature_dim=RESNET_FEATURES), RESNET_FEATURES
        elif c.encoder == "small":
            self.image, image_dim = conv_encoder(c.channels), 2 * c.channels
        else:
            raise ValueError(f"encoder must be one of {', '.join(IMAGE_ENCODERS)}, got {c.encoder!r}")
        self.normalizer = ObservationNormalizer(ROBOT_STATE_KEYS)
        self.step_dim = image_dim + robot_state_size(c.goal)
        self.dim = c.obs_horizon * self.step_dim

    def steps(self, obs: TensorDict) -> torch.Tensor:
        """(B, T) observations -> (B, T, step_dim) features of each step."""
        b, t = obs.batch_size[:2]
        flat = obs.reshape(b * t)
        if self.encoder_kind == "resnet18" and min(flat["rgb"].shape[-3:-1]) <= RESNET_REDUCTION:
            raise ValueError(f"Diffusion Policy's ResNet-18 encoder reduces the picture {RESNET_REDUCTION}-fold: a "
                             f"{flat['rgb'].shape[-3]} x {flat['rgb'].shape[-2]} image leaves it one cell, where the "
                             f"spatial soft-argmax sees nothing; give a camera of more than {RESNET_REDUCTION} px "
                             f"(--camera-size 64) or --image-encoder small")
        features = self.image(VisualPerception.image_tensor(flat["rgb"], flat["depth"], self.white_balance))
        return torch.cat([features, robot_state(self.normalizer, flat, self.goal)], -1).reshape(b, t, -1)

    def forward(self, obs: TensorDict) -> torch.Tensor:
        return self.steps(obs).flatten(1)


@register_policy("diffusion_policy", DiffusionPolicyConfig)
class DiffusionPolicy(Policy):
    averages_own_weights = True  # its EMA, with the denoiser's own schedule
    supervised_steps = 1  # a window is one sample: the chunk of its current step
    training_defaults = dict(lr=1e-4, batch_size=64)

    def __init__(self, config: Optional[DiffusionPolicyConfig] = None):
        super().__init__()
        from diffusers import DDIMScheduler, DDPMScheduler

        self.config = c = config or DiffusionPolicyConfig()
        if not 1 <= c.action_horizon <= c.pred_horizon - c.obs_horizon + 1:
            raise ValueError(f"action_horizon must be in 1..pred_horizon - obs_horizon + 1, got {c.action_horizon}")
        self.required_keys = policy_inputs(c.goal)
        self.encoder = ObservationEncoder(c)
        self.target_head = TargetLabelHead(self.encoder.step_dim)
        self.yaw_head = YawLabelHead(self.encoder.step_dim, c.yaw_period) if c.yaw_period > 0 else None
        self.denoiser = ConditionalUnet1D(ACTION_DIM, self.encoder.dim, c.down_dims, c.kernel_size, c.step_embed_dim)
        # the acting copy, an EMA of the trained weights; not trained itself
        self.ema = nn.ModuleDict(dict(encoder=copy.deepcopy(self.encoder), denoiser=copy.deepcopy(self.denoiser)))
        self.ema.requires_grad_(False)
        schedule = dict(num_train_timesteps=c.train_steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                        prediction_type="epsilon")
        self.train_scheduler = DDPMScheduler(**schedule)
        self.sample_scheduler = DDIMScheduler(**schedule)
        self.register_buffer("action_low", -torch.ones(ACTION_DIM))
        self.register_buffer("action_high", torch.ones(ACTION_DIM))
        self._chunks = ChunkQueue(c.action_horizon)  # (B, action_horizon, 7) actions
        self._obs_history: Optional[TensorDict] = None

    @property
    def window(self) -> int:
        """Consecutive steps each training sample needs: the chunk, which begins with the observation history
        (Chi et al.: chunk[k] is the action at t - obs_horizon + 1 + k, so chunk[obs_horizon - 1] is now's)."""
        return self.config.pred_horizon

    @property
    def replan_every(self) -> int:
        """Control steps one sampled chunk serves: the action horizon."""
        return self.config.action_horizon

    @property
    def padding(self) -> tuple[int, int]:
        """Steps each episode is padded with before and after (:func:`bvcf.data.dataset.pad_episodes`): the first
        observation repeated, as ``act`` repeats it, and the last action, so that every real step, the last ones
        of an episode included, is the current step of some training window."""
        c = self.config
        return c.obs_horizon - 1, c.pred_horizon - c.obs_horizon

    def fit_to_data(self, steps: TensorDict) -> None:
        """The demonstrations' action range, which the denoiser works in ([-1, 1] after normalising), and
        the observation statistics."""
        self.encoder.normalizer.fit(steps["observation"])
        self.ema["encoder"].normalizer.load_state_dict(self.encoder.normalizer.state_dict())
        actions = steps["action"].float()
        low, high = actions.min(0).values, actions.max(0).values
        flat = (high - low) < 1e-4  # a dimension the demonstrations never move
        self.action_low.copy_(torch.where(flat, low - 1e-2, low).clamp(min=-1))
        self.action_high.copy_(torch.where(flat, high + 1e-2, high).clamp(max=1))

    def normalize(self, action: torch.Tensor) -> torch.Tensor:
        return 2 * (action - self.action_low) / (self.action_high - self.action_low) - 1

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x.clamp(-1, 1) + 1) / 2 * (self.action_high - self.action_low) + self.action_low

    def chunk_target(self, batch: TensorDict) -> tuple[TensorDict, torch.Tensor]:
        """(observation history (B, obs_horizon), action chunk (B, pred_horizon, 7)) of a training window: the
        chunk begins with the history's first step, so its element obs_horizon - 1 is the action taken at
        the last observation, the one ``act`` executes first."""
        c = self.config
        return batch["observation"][:, : c.obs_horizon], batch["action"][:, : c.pred_horizon].float()

    def loss(self, batch: TensorDict) -> TensorDict:
        c = self.config
        obs, chunk = self.chunk_target(batch)
        actions = self.normalize(chunk)
        features = self.encoder.steps(obs)
        cond = features.flatten(1)
        noise = torch.randn_like(actions)
        steps = torch.randint(0, c.train_steps, (actions.shape[0],), device=actions.device)
        noisy = self.train_scheduler.add_noise(actions, noise, steps)
        loss = F.mse_loss(self.denoiser(noisy, steps, cond), noise)
        now = c.obs_horizon - 1  # the scaffold's labels at the current (last observed) step
        labels = {name: batch[name][:, now] for name in LABELS if name in batch.keys()}
        auxiliary = label_losses(self.target_head, self.yaw_head, features[:, now], obs["tcp_pose"][:, now, :3],
                                 labels)
        terms = dict(loss_task=loss.detach(), **{name: term.detach() for name, term in auxiliary.items()})
        loss = loss + sum(auxiliary.values())
        return TensorDict(loss=loss, **terms, batch_size=[])

    def optimizer(self, lr: float) -> torch.optim.Optimizer:
        """The reference's AdamW (betas 0.95 / 0.999, weight decay 1e-6)."""
        return torch.optim.AdamW([p for p in self.parameters() if p.requires_grad], lr=lr, betas=(0.95, 0.999),
                                 weight_decay=1e-6, fused=True)

    def ema_decay_after(self, step: int) -> float:
        """The EMA's decay at optimizer step ``step`` (0 the first): the reference's warm-up (``EMAModel`` with
        inv_gamma 1), so that the early, still random weights leave the average quickly."""
        c = self.config
        if c.ema_power is None:
            return c.ema_decay
        return min(c.ema_decay, 1.0 - (1.0 + step) ** -c.ema_power)

    @torch.no_grad()
    def after_optimizer_step(self, step: int) -> None:
        decay = self.ema_decay_after(step)
        for name, module in (("encoder", self.encoder), ("denoiser", self.denoiser)):
            for ema, live in zip(self.ema[name].parameters(), module.parameters()):
                ema.lerp_(live, 1 - decay)
            for ema, live in zip(self.ema[name].buffers(), module.buffers()):
                ema.copy_(live)

    @torch.no_grad()
    def sample(self, obs_window: TensorDict, inference_steps: Optional[int] = None,
               generator: Union[torch.Generator, Sequence[torch.Generator], None] = None) -> torch.Tensor:
        """(B, obs_horizon) observations -> (B, pred_horizon, 7) actions, DDIM with the EMA weights. The
        starting noise comes from ``generator``, or from one generator per row (a sequence of B)."""
        c = self.config
        cond = self.ema["encoder"](obs_window)
        b = cond.shape[0]
        shape = (c.pred_horizon, ACTION_DIM)
        if isinstance(generator, Sequence):
            x = torch.stack([torch.randn(shape, generator=g, device=cond.device) for g in generator])
        else:
            x = torch.randn((b, *shape), generator=generator, device=cond.device)
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(inference_steps or c.inference_steps)
        for t in scheduler.timesteps:
            eps = self.ema["denoiser"](x, t.expand(b).to(cond.device), cond)
            x = scheduler.step(eps, t, x).prev_sample
        return self.unnormalize(x)

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        if self._chunks.index is None or env_ids is None:
            self._chunks.clear()
            self._obs_history = None
            return
        self._chunks.clear(env_ids)
        self._fresh[env_ids] = True
        for row in env_ids.tolist():
            self._noise[row].manual_seed(SAMPLER_SEED)

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        c = self.config
        b = obs.batch_size[0]
        current = obs.select(*self.required_keys)[:, None]
        if not self._chunks.fits(b):
            self._obs_history = current.expand(b, c.obs_horizon).clone()  # the first step, repeated
            self._chunks.start(b, obs.device)
            self._fresh = torch.zeros(b, dtype=torch.bool, device=obs.device)
            # each env's sampler noise starts afresh with its episode, so that an episode depends on its seed
            # alone, not on the episodes or the rows beside it
            self._noise = [torch.Generator(obs.device).manual_seed(SAMPLER_SEED) for _ in range(b)]
        else:
            rolled = torch.cat([self._obs_history[:, 1:], current], 1)
            # an env just reset starts its history from its first observation, repeated
            fresh = self._fresh
            if bool(fresh.any()):
                rolled[fresh] = current[fresh].expand(-1, c.obs_horizon).clone()
                self._fresh[:] = False
            self._obs_history = rolled
        need = self._chunks.spent()
        if len(need):
            chunk = self.sample(self._obs_history[need], generator=[self._noise[row] for row in need.tolist()])
            self._chunks.fill(need, chunk[:, c.obs_horizon - 1 : c.obs_horizon - 1 + c.action_horizon])
        return TensorDict(action=self._chunks.pop(), batch_size=obs.batch_size)
