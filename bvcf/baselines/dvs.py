"""DVS, deep visual servoing: a CNN from the wrist RGB-D image straight to the end-effector command.

Behaviour cloning on the demonstrations, as in end-to-end visual servoing
(Bateux et al., ICRA 2018; Saxena et al., IROS 2017): the image goes through
a convolutional encoder, the arm's state (joint positions, TCP pose) is
appended after it, and an MLP outputs the normalised ``pd_ee_delta_pose``
action. It is one-way: the command never feeds back into vision; there is no
uncertainty, fusion weight or memory. The loss is the weighted action error
of BVCF's L_task (:func:`bvcf.model.policy.weighted_action_error`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from tensordict import TensorDict
from torch import nn

from bvcf.data.normalization import ObservationNormalizer
from bvcf.envs import ACTION_DIM, PROPRIO_SIZES
from bvcf.model.perception import VisualPerception
from bvcf.layers import conv_encoder, weighted_action_error
from bvcf.policy import Policy, register_policy


@dataclass
class DVSConfig:
    channels: int = 32
    hidden: int = 256
    translation_weight: float = 10.0


STATE_KEYS = ("qpos", "tcp_pose")
"""the arm's state appended to the image features"""


@register_policy("dvs", DVSConfig)
class DVSPolicy(Policy):
    required_keys = ("rgb", "depth", "qpos", "tcp_pose")

    def __init__(self, config: Optional[DVSConfig] = None):
        super().__init__()
        self.config = c = config or DVSConfig()
        self.encoder = conv_encoder(c.channels)
        self.normalizer = ObservationNormalizer(STATE_KEYS)
        state_dim = sum(PROPRIO_SIZES[k] for k in STATE_KEYS)
        self.head = nn.Sequential(nn.Linear(2 * c.channels + state_dim, c.hidden), nn.ReLU(),
                                  nn.Linear(c.hidden, c.hidden), nn.ReLU(), nn.Linear(c.hidden, ACTION_DIM))

    def forward(self, obs: TensorDict) -> torch.Tensor:
        """(B,) observations -> (B, 7) actions in [-1, 1]."""
        image = VisualPerception.image_tensor(obs["rgb"], obs["depth"])
        state = self.normalizer.cat(obs, STATE_KEYS)
        return torch.tanh(self.head(torch.cat([self.encoder(image), state], -1)))

    def fit_to_data(self, steps: TensorDict) -> None:
        """The observation statistics of the demonstrations."""
        self.normalizer.fit(steps["observation"])

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        """Nothing to forget: DVS has no memory."""

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        return TensorDict(action=self.forward(obs), batch_size=obs.batch_size)

    def loss(self, batch: TensorDict) -> TensorDict:
        obs = batch["observation"]
        flat = obs.reshape(-1)
        action = self.forward(flat)
        loss = weighted_action_error(action, batch["action"].reshape(-1, ACTION_DIM).float(),
                                     self.config.translation_weight)
        return TensorDict(loss=loss, loss_task=loss.detach(), batch_size=[])
