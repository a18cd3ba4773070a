"""The input probe tells a policy that reads the image from one that reads the arm's state."""

import pytest
import torch
from tensordict import TensorDict
from test_model import fake_batch

from bvcf.policy_interface import Policy
from bvcf.probe import partner_index, swap_sensitivities


class _Reads(Policy):
    """Translation from one observation key (its first three numbers, or the image's mean colour)."""

    def __init__(self, key):
        super().__init__()
        self.key = key

    def reset(self, env_ids=None):
        pass

    def act(self, obs):
        x = obs[self.key].float()
        translation = x.flatten(1, -2).mean(1) / 255 if self.key == "rgb" else x[:, :3]
        action = torch.cat([translation, torch.zeros(x.shape[0], 4)], -1)
        return TensorDict(action=action, batch_size=obs.batch_size)


def _states(seeds=4, steps=2):
    return fake_batch(b=seeds * steps, t=1, seed=3)["observation"][:, 0]


def test_partner_is_the_next_seed_at_the_same_step():
    assert partner_index(3, 2).tolist() == [1, 2, 0, 4, 5, 3]
    with pytest.raises(ValueError, match="at least 2 seeds"):
        partner_index(1, 4)


def test_a_policy_that_reads_only_the_arm_state_has_no_image_sensitivity():
    obs = _states()
    policy = _Reads("qpos")
    expert = policy.act(obs)["action"]  # the policy imitates this expert perfectly
    figures = swap_sensitivities(policy, obs, expert, partner_index(4, 2))
    assert figures["imitation error"] == 0.0
    assert figures["image sensitivity"] == 0.0
    assert figures["arm state sensitivity"] > 0.1


def test_a_policy_that_reads_only_the_image_has_no_state_sensitivity():
    obs = _states()
    figures = swap_sensitivities(_Reads("rgb"), obs, torch.zeros(8, 7), partner_index(4, 2))
    assert figures["arm state sensitivity"] == 0.0
    assert figures["image sensitivity"] > 0.0
    assert figures["imitation error"] > 0.0
