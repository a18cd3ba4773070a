"""Building blocks several methods share: the behaviour-cloning action error and the RGB-D encoders."""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import nn


def weighted_action_error(action: torch.Tensor, target: torch.Tensor, translation_weight: float,
                          labelled: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Mean squared error of normalised actions, the three translation dimensions weighted (see
    ``BVCFConfig.translation_weight``): the behaviour-cloning term every method trained on demonstrations uses.
    ``labelled`` (the actions' leading shape, bool): the steps whose command is a label; the mean is over those
    (0 where there are none)."""
    weight = torch.ones(action.shape[-1], device=action.device)
    weight[:3] = translation_weight
    squared = weight * (action - target) ** 2
    if labelled is None:
        return squared.mean()
    return masked_mean(squared.mean(-1), labelled.reshape(squared.shape[:-1]))


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The mean of ``values`` where ``mask`` (same shape, bool) holds, 0 where it holds nowhere."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


class SpatialSoftArgmax(nn.Module):
    """(B, K, h, w) feature maps -> (B, 2K): each map's expected (x, y) in [-1, 1] under its softmax over pixels
    (Levine et al. 2016's spatial softmax, which Diffusion Policy's reference encoder uses in place of global
    average pooling: averaging throws away where in the image a feature is, and with it where the object is)."""

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        b, k, h, w = maps.shape
        p = torch.softmax(maps.flatten(2), dim=-1).view(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        x = (p.sum(2) * xs).sum(-1)
        y = (p.sum(3) * ys).sum(-1)
        return torch.stack([x, y], -1).flatten(1)


def conv_encoder(channels: int) -> nn.Sequential:
    """RGB-D (B, 4, H, W) -> (B, 2 * channels) features: four convolutions (three strided), a 1x1 convolution to
    ``channels`` keypoint maps, and a spatial soft-argmax (each map's expected image position)."""
    c = channels
    return nn.Sequential(
        nn.Conv2d(4, c, 5, stride=2, padding=2), nn.GroupNorm(4, c), nn.ReLU(),
        nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.Conv2d(2 * c, 2 * c, 3, stride=2, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.Conv2d(2 * c, 2 * c, 3, stride=1, padding=1), nn.GroupNorm(4, 2 * c), nn.ReLU(),
        nn.Conv2d(2 * c, c, 1), SpatialSoftArgmax())


class ResidualBlock(nn.Module):
    """ResNet's basic block (two 3x3 convolutions and the identity, or a strided 1x1 projection, beside them),
    with GroupNorm in place of BatchNorm: one group per 16 channels, as Diffusion Policy's encoder replaces it
    (batch statistics and an EMA of the weights do not go together)."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.GroupNorm(cout // 16, cout), nn.ReLU(),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.GroupNorm(cout // 16, cout))
        self.skip = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.GroupNorm(cout // 16, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.body(x) + self.skip(x))


def resnet18_encoder(width: int = 64, keypoints: int = 32, feature_dim: int = 64) -> nn.Sequential:
    """RGB-D (B, 4, H, W) -> (B, feature_dim): ResNet-18 (a 7x7 stem with max pooling, four stages of two
    :class:`ResidualBlock` of ``width`` x 1-2-4-8 channels; 64 is ResNet-18's own, a multiple of 16), its global
    pooling and classifier replaced by a 1x1 convolution to ``keypoints`` maps, a spatial soft-argmax and a linear
    layer, as in Diffusion Policy's image encoder (robomimic's ``VisualCore`` with ``SpatialSoftmax``). Randomly
    initialised: no pretrained weights."""
    if width < 16 or width % 16:
        raise ValueError(f"the ResNet-18 width must be a multiple of 16 (one GroupNorm group per 16 channels), "
                         f"got {width}")
    widths = tuple(width * m for m in (1, 2, 4, 8))
    stages = []
    for k, channels in enumerate(widths):
        cin = widths[max(k - 1, 0)]
        stages += [ResidualBlock(cin, channels, 1 if k == 0 else 2), ResidualBlock(channels, channels, 1)]
    return nn.Sequential(
        nn.Conv2d(4, width, 7, stride=2, padding=3, bias=False), nn.GroupNorm(width // 16, width), nn.ReLU(),
        nn.MaxPool2d(3, stride=2, padding=1), *stages,
        nn.Conv2d(widths[-1], keypoints, 1), SpatialSoftArgmax(), nn.Linear(2 * keypoints, feature_dim))


class ChunkQueue:
    """The action chunk each env is executing, one row per env, for a method that plans ``horizon`` steps at once:
    :meth:`spent` names the envs that need a new chunk (theirs is used up, or they were reset), :meth:`fill` hands
    them one, :meth:`pop` gives every env its next item."""

    def __init__(self, horizon: int):
        self.horizon = horizon
        self.items: Optional[torch.Tensor] = None  # (B, horizon, ...), made by the first fill
        self.index: Optional[torch.Tensor] = None  # (B,) each env's next item; horizon: spent

    def fits(self, envs: int) -> bool:
        """Whether it is running for a batch of ``envs``."""
        return self.index is not None and len(self.index) == envs

    def start(self, envs: int, device) -> None:
        """``envs`` envs, every chunk spent."""
        self.items = None
        self.index = torch.full((envs,), self.horizon, dtype=torch.long, device=device)

    def clear(self, env_ids: Optional[torch.Tensor] = None) -> None:
        """Spend the chunks of ``env_ids``; with None, forget the batch (the next act starts it again)."""
        if self.index is None or env_ids is None:
            self.items = self.index = None
            return
        self.index[env_ids] = self.horizon

    def spent(self) -> torch.Tensor:
        return (self.index >= self.horizon).nonzero()[:, 0]

    def fill(self, env_ids: torch.Tensor, chunk: torch.Tensor) -> None:
        """(len(env_ids), horizon, ...) new chunks for ``env_ids``, executed from their first item."""
        if self.items is None:
            self.items = chunk.new_zeros((len(self.index), *chunk.shape[1:]))
        self.items[env_ids] = chunk
        self.index[env_ids] = 0

    def pop(self) -> torch.Tensor:
        """(B, ...) every env's next item."""
        item = self.items[torch.arange(len(self.index), device=self.index.device), self.index]
        self.index += 1
        return item


ROBOT_STATE_KEYS = ("qpos", "qvel", "tcp_pose", "ft_wrench")
"""the proprioceptive and F/T observation keys every learned vision-based method reads beside the image"""


def robot_state_size(goal: bool) -> int:
    """The width of :func:`robot_state`."""
    from bvcf.envs import GOAL_SIZE, state_size

    return state_size(ROBOT_STATE_KEYS) + (GOAL_SIZE if goal else 0)


def robot_state(normalizer, obs, goal: bool) -> torch.Tensor:
    """(B, robot_state_size) the normalised joint state, TCP pose and wrist wrench, and, with ``goal``, the goal
    relative to the TCP in dm: the non-image inputs every learned method gets alike."""
    state = normalizer.cat(obs, ROBOT_STATE_KEYS)
    if not goal:
        return state
    return torch.cat([state, (obs["goal_position"].float() - obs["tcp_pose"][..., :3].float()) * 10.0], -1)


TARGET_LABEL_WEIGHT = 0.1
"""weight of a baseline's auxiliary target term beside its own loss (BVCF's target term has weight 1 in L_task)"""


class TargetLabelHead(nn.Module):
    """An auxiliary head on a method's features: the task scaffold's ``target_position`` label (m, world) as an
    offset from the TCP. Every method that learns from demonstrations has one, so that the privileged label
    supervises each alike; BVCF's own target estimate plays this part for it."""

    def __init__(self, dim: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 3))

    def forward(self, features: torch.Tensor, tcp_position: torch.Tensor) -> torch.Tensor:
        """(B, dim), (B, 3) -> (B, 3) m: the estimated target (the net's output is in dm from the TCP)."""
        return tcp_position.float() + self.net(features) / 10.0

    def loss(self, features: torch.Tensor, tcp_position: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        """The squared miss in dm (a 10 cm miss costs 1), as BVCF's target term of L_task, times
        :data:`TARGET_LABEL_WEIGHT`."""
        miss = (self(features, tcp_position) - label.float()) * 10.0
        return TARGET_LABEL_WEIGHT * (miss ** 2).sum(-1).mean()


class YawLabelHead(nn.Module):
    """An auxiliary head on a method's features: the task scaffold's ``target_yaw_error`` label, the turn (rad)
    the held body needs about the vertical, modulo the task's ``period``. It predicts the unit vector of the
    turn times 2 pi / period, which stays continuous where the symmetry wraps the angle. Every method that learns
    from demonstrations has one where the scaffold offers the label; BVCF's yaw servo acts on its estimate."""

    def __init__(self, dim: int, period: float, hidden: int = 64):
        super().__init__()
        if not 0 < period <= 2 * math.pi:
            raise ValueError(f"the yaw label's period must be in (0, 2 pi] rad, got {period}")
        self.period = float(period)
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 2))

    def vector(self, features: torch.Tensor) -> torch.Tensor:
        """(B, dim) -> (B, 2): the estimated (cos, sin) of the turn times 2 pi / period."""
        return self.net(features)

    def turn(self, vector: torch.Tensor) -> torch.Tensor:
        """(B, 2) :meth:`vector` -> (B,) rad, in [-period / 2, period / 2)."""
        return torch.atan2(vector[:, 1], vector[:, 0]) * self.period / (2 * math.pi)

    def loss(self, vector: torch.Tensor, label: torch.Tensor, weight: float = TARGET_LABEL_WEIGHT) -> torch.Tensor:
        """``weight`` times the squared error of :meth:`vector` against the label's unit vector (a quarter of the
        period off costs 2)."""
        angle = label.float().reshape(-1) * (2 * math.pi / self.period)
        return weight * ((vector - torch.stack([angle.cos(), angle.sin()], -1)) ** 2).sum(-1).mean()


def label_losses(target_head: TargetLabelHead, yaw_head: Optional[YawLabelHead], features: torch.Tensor,
                 tcp_position: torch.Tensor, labels: dict) -> dict:
    """A baseline's auxiliary terms, by name (``loss_target``, ``loss_yaw``), for the scaffold's labels in
    ``labels`` (name -> (B, ...) tensor, one per row of ``features``); a label the scaffold does not offer is not
    in ``labels`` and gives no term."""
    terms = {}
    if "target_position" in labels:
        terms["loss_target"] = target_head.loss(features, tcp_position, labels["target_position"])
    if yaw_head is not None and "target_yaw_error" in labels:
        terms["loss_yaw"] = yaw_head.loss(yaw_head.vector(features), labels["target_yaw_error"])
    return terms
