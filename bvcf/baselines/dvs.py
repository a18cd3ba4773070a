"""DVS, deep visual servoing: a CNN from the wrist RGB-D image straight to the end-effector command.

Behaviour cloning on the demonstrations, as in end-to-end visual servoing
(Bateux et al., ICRA 2018; Saxena et al., IROS 2017): the image goes through
a convolutional encoder, the arm's state (joint positions, TCP pose) is
appended after it (with the wrist wrench and, where the task gives one, the
goal: the inputs every learned method gets), and an MLP outputs the normalised
``pd_ee_delta_pose`` action. It is one-way: the command never feeds back into vision; there is no
uncertainty, fusion weight or memory. The loss is the weighted action error
of BVCF's L_task (:func:`bvcf.layers.weighted_action_error`), plus, where the
task scaffold gives the label, an auxiliary head's error on the target position.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Optional

import torch
from tensordict import TensorDict
from torch import nn

from bvcf.data.normalization import ObservationNormalizer
from bvcf.envs import ACTION_DIM, policy_inputs
from bvcf.model.perception import WHITE_BALANCE, VisualPerception
from bvcf.layers import (ROBOT_STATE_KEYS, TargetLabelHead, YawLabelHead, conv_encoder, label_losses, robot_state,
                         robot_state_size, weighted_action_error)
from bvcf.policy_interface import Policy, register_policy
from bvcf.tasks.scaffold import LABELS


@dataclass
class DVSConfig:
    """Args:
        channels: image encoder width (features: 2 x channels).
        hidden: MLP width.
        translation_weight: weight of the translation dimensions in the action error.
        goal: the task gives ``goal_position``, an input (set by bvcf.train).
        yaw_period: rad, the period of the scaffold's ``target_yaw_error`` label, learned by an auxiliary head
            (set by bvcf.train; 0: none).
        white_balance: the wrist RGB goes in white-balanced (:func:`bvcf.model.perception.gray_world`).
    """

    channels: int = 32
    hidden: int = 256
    translation_weight: float = 10.0
    goal: bool = False
    yaw_period: float = 0.0
    white_balance: bool = WHITE_BALANCE

    added_fields: ClassVar[dict] = dict(white_balance=False)
    """fields added after checkpoints were written, with the value those checkpoints were trained with"""


@register_policy("dvs", DVSConfig)
class DVSPolicy(Policy):
    masks_action_labels = True

    def __init__(self, config: Optional[DVSConfig] = None):
        super().__init__()
        self.config = c = config or DVSConfig()
        self.required_keys = policy_inputs(c.goal)
        self.encoder = conv_encoder(c.channels)
        self.normalizer = ObservationNormalizer(ROBOT_STATE_KEYS)
        features = 2 * c.channels + robot_state_size(c.goal)
        self.head = nn.Sequential(nn.Linear(features, c.hidden), nn.ReLU(),
                                  nn.Linear(c.hidden, c.hidden), nn.ReLU(), nn.Linear(c.hidden, ACTION_DIM))
        self.target_head = TargetLabelHead(features)
        self.yaw_head = YawLabelHead(features, c.yaw_period) if c.yaw_period > 0 else None

    def features(self, obs: TensorDict) -> torch.Tensor:
        """(B,) observations -> (B, F): image features and the robot's state."""
        image = VisualPerception.image_tensor(obs["rgb"], obs["depth"], self.config.white_balance)
        return torch.cat([self.encoder(image), robot_state(self.normalizer, obs, self.config.goal)], -1)

    def forward(self, obs: TensorDict) -> torch.Tensor:
        """(B,) observations -> (B, 7) actions in [-1, 1]."""
        return torch.tanh(self.head(self.features(obs)))

    def fit_to_data(self, steps: TensorDict) -> None:
        """The observation statistics of the demonstrations."""
        self.normalizer.fit(steps["observation"])

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        """Nothing to forget: DVS has no memory."""

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        return TensorDict(action=self.forward(obs), batch_size=obs.batch_size)

    def loss(self, batch: TensorDict) -> TensorDict:
        flat = batch["observation"].reshape(-1)
        features = self.features(flat)
        action = torch.tanh(self.head(features))
        loss = weighted_action_error(action, batch["action"].reshape(-1, ACTION_DIM).float(),
                                     self.config.translation_weight, batch.get("action_labelled", None))
        labels = {name: batch[name].flatten(0, 1) for name in LABELS if name in batch.keys()}
        auxiliary = label_losses(self.target_head, self.yaw_head, features, flat["tcp_pose"][:, :3], labels)
        terms = dict(loss_task=loss.detach(), **{name: term.detach() for name, term in auxiliary.items()})
        loss = loss + sum(auxiliary.values())
        return TensorDict(loss=loss, **terms, batch_size=[])
