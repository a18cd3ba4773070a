"""The baselines behind the policy interface: they learn on a tiny dataset and act with BVCF's action layout."""

import pytest
import torch
from test_model import fake_batch

from bvcf.registry import METHODS, build_policy, method_config

LEARNED = ["static_attention", "dvs"]


def overfit(policy, batch, steps=60, lr=1e-3):
    optimizer = torch.optim.Adam(policy.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        loss = policy.loss(batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    return losses


@pytest.mark.parametrize("method", LEARNED)
def test_learned_baselines_fit_a_tiny_dataset_and_act_in_the_action_layout(method):
    torch.manual_seed(0)
    policy = build_policy(method, method_config(method))
    batch = fake_batch(b=2, t=3)
    losses = overfit(policy, batch)
    assert losses[-1] < 0.7 * losses[0], losses[::10]
    policy.reset()
    out = policy.act(batch["observation"][:, 0])
    assert out["action"].shape == (2, 7)
    assert bool((out["action"].abs() <= 1).all())


def test_static_attention_fuses_with_one_learned_weight_for_every_input():
    torch.manual_seed(0)
    policy = build_policy("static_attention", method_config("static_attention"))
    first, second = fake_batch(b=2, t=1, seed=1), fake_batch(b=2, t=1, seed=2)
    w = [policy.act(b["observation"][:, 0])["w_v"] for b in (first, second)]
    torch.testing.assert_close(w[0], w[1])
    assert "attention" not in policy.act(first["observation"][:, 0]).keys()  # no temporal graph
    overfit(policy, fake_batch(), steps=5)
    assert float(policy.uaaf.static_logit.detach()) != 0.0  # the weight is learned


def test_an_unknown_method_lists_the_registered_ones():
    with pytest.raises(ValueError) as error:
        method_config("openvla-7b")
    for name in METHODS:
        assert name in str(error.value)
