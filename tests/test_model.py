"""BVCF, equation by equation, on hand-computed cases; gradients through the control path."""

import math

import pytest
import torch
from tensordict import TensorDict

from bvcf.model.control import SlidingModeImpedance, lyapunov_hinge, point_interaction_matrix
from bvcf.model.fusion import uaaf_weights
from bvcf.model.gat_tf import GraphAttention
from bvcf.model.perception import back_project, camera_to_world, entropy, spatial_softmax
from bvcf.model.policy import BVCFConfig, BVCFPolicy


def test_uniform_spatial_softmax_has_entropy_log_hw():
    p = spatial_softmax(torch.zeros(2, 3, 4, 5))
    torch.testing.assert_close(entropy(p), torch.full((2, 3), math.log(20.0)))
    peaked = torch.zeros(1, 1, 4, 5)
    peaked[..., 2, 3] = 50.0
    assert float(entropy(spatial_softmax(peaked))) < 1e-3


def test_known_pixel_and_depth_back_project_to_the_known_point():
    intrinsic = torch.tensor([[[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]]])
    point = back_project(torch.tensor([[[42.0, 22.0]]]), torch.tensor([[2.0]]), intrinsic)
    torch.testing.assert_close(point, torch.tensor([[[0.2, -0.2, 2.0]]]))
    # a camera at (1, 0, 0.5) looking along world +x: OpenCV z = world x, x = -world y, y = -world z
    rotation = torch.tensor([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    position = torch.tensor([1.0, 0.0, 0.5])
    extrinsic = torch.cat([rotation, (-rotation @ position)[:, None]], 1)[None]
    torch.testing.assert_close(camera_to_world(point, extrinsic), torch.tensor([[[3.0, -0.2, 0.7]]]))


def test_uaaf_is_even_at_equal_uncertainty_and_shifts_away_from_the_uncertain_branch():
    w_v, w_c = uaaf_weights(torch.tensor([1.3]), torch.tensor([1.3]), beta=2.0)
    torch.testing.assert_close(w_v, torch.tensor([0.5])) and torch.testing.assert_close(w_c, torch.tensor([0.5]))
    w_v, w_c = uaaf_weights(torch.tensor([3.0]), torch.tensor([1.0]), beta=1.0)
    assert float(w_v) < 0.5 < float(w_c)
    torch.testing.assert_close(w_v, torch.tensor([math.exp(-3) / (math.exp(-3) + math.exp(-1))]))
    sharper, _ = uaaf_weights(torch.tensor([3.0]), torch.tensor([1.0]), beta=4.0)
    assert float(sharper) < float(w_v)


def test_sliding_mode_law_drives_s_to_zero_and_keeps_the_lyapunov_condition():
    control = SlidingModeImpedance(lam=4.0, switching_gain=0.5, boundary=0.05, dt=0.01)
    x, v = torch.zeros(1, 3), torch.tensor([[0.2, -0.1, 0.0]])
    target, force = torch.tensor([[0.1, 0.05, -0.08]]), torch.zeros(1, 3)
    norms = []
    with torch.no_grad():
        for _ in range(400):
            out = control(x, v, target, force)
            norms.append(float(out.s.norm()))
            v = out.v_cmd  # the nominal model: the arm reaches the command within the step
            x = x + v * control.dt
    assert norms[-1] < 0.02 * norms[0]
    assert float((target - x).norm()) < 5e-3


def test_lyapunov_hinge_is_zero_when_the_decrease_condition_holds():
    s = torch.tensor([[0.3, -0.4, 0.0]])  # ||s|| = 0.5
    assert float(lyapunov_hinge(torch.tensor([-0.1]), s, eta=0.1)) == 0.0  # -0.1 <= -0.05
    assert float(lyapunov_hinge(torch.tensor([0.2]), s, eta=0.1)) == pytest.approx(0.25)


def test_point_interaction_matrix_predicts_feature_motion():
    normalized, depth = torch.tensor([[[0.1, -0.2]]]), torch.tensor([[0.5]])
    velocity = torch.tensor([0.01, 0.02, 0.03])
    jacobian = point_interaction_matrix(normalized, depth)[0]
    # a static point seen from a camera moving with v: X' = X - v dt, x = X / Z
    point = torch.tensor([0.1 * 0.5, -0.2 * 0.5, 0.5])
    dt = 1e-4
    moved = point - velocity * dt
    numeric = (moved[:2] / moved[2] - point[:2] / point[2]) / dt
    torch.testing.assert_close(jacobian @ velocity, numeric, atol=1e-3, rtol=1e-3)


def test_graph_attention_rows_are_distributions():
    layer = GraphAttention(dim=8, heads=3, head_dim=5)
    out, alpha = layer(torch.randn(2, 4, 8))
    assert out.shape == (2, 4, 15) and alpha.shape == (2, 3, 4, 4)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(2, 3, 4))


def fake_batch(b=2, t=3, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    intrinsic = torch.tensor([[size * 0.9, 0, size / 2], [0, size * 0.9, size / 2], [0, 0, 1.0]])
    extrinsic = torch.tensor([[1.0, 0, 0, 0.1], [0, -1, 0, 0.0], [0, 0, -1, 0.4]])
    obs = TensorDict(
        rgb=torch.randint(0, 255, (b, t, size, size, 3), generator=g, dtype=torch.uint8),
        depth=torch.randint(200, 600, (b, t, size, size, 1), generator=g).to(torch.int16),
        intrinsic=intrinsic.expand(b, t, 3, 3).clone(), extrinsic=extrinsic.expand(b, t, 3, 4).clone(),
        qpos=torch.randn(b, t, 8, generator=g) * 0.3, qvel=torch.randn(b, t, 8, generator=g) * 0.1,
        tcp_pose=torch.cat([torch.randn(b, t, 3, generator=g) * 0.1, torch.tensor([0.0, 1, 0, 0]).expand(b, t, 4)], -1),
        ft_wrench=torch.randn(b, t, 6, generator=g), batch_size=[b, t])
    action = torch.rand(b, t, 7, generator=g) * 2 - 1
    return TensorDict(observation=obs, action=action, batch_size=[b, t])


def _perception_grad(policy, quantity):
    policy.zero_grad()
    batch = fake_batch()
    if quantity == "V":  # the control branch's Lyapunov function alone: vision reaches it only via control
        policy._step_features(batch["observation"].reshape(-1))["ctrl"].V.sum().backward()
    else:
        policy.loss(batch)["loss"].backward()
    grads = [p.grad for p in policy.perception.trunk.parameters()]
    return sum(float(g.abs().sum()) for g in grads if g is not None)


@pytest.mark.parametrize("quantity", ["V", "loss"])
def test_gradient_reaches_vision_through_the_control_path_unless_no_e2e(quantity):
    torch.manual_seed(0)
    e2e = BVCFPolicy(BVCFConfig(lambda_2=0.0))
    assert _perception_grad(e2e, quantity) > 0
    torch.manual_seed(0)
    detached = BVCFPolicy(BVCFConfig(lambda_2=0.0, e2e=False))
    assert _perception_grad(detached, quantity) == 0.0


def test_act_returns_the_action_and_its_diagnostics_and_resets_memory():
    torch.manual_seed(0)
    policy = BVCFPolicy()
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    first = policy.act(obs)
    assert first["action"].shape == (2, 7) and bool((first["action"].abs() <= 1).all())
    assert first["attention"].shape == (2, 4, 4, 4)
    torch.testing.assert_close(first["w_v"] + first["w_c"], torch.ones(2))
    second = policy.act(obs)
    assert not torch.allclose(first["action"], second["action"])  # the LSTM remembers
    policy.reset()
    torch.testing.assert_close(policy.act(obs)["action"], first["action"])


@pytest.mark.parametrize("switch", ["uaaf", "gat_tf"])
def test_ablation_switches(switch):
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(**{switch: False}))
    out = policy.act(fake_batch(b=1, t=1)["observation"][:, 0])
    if switch == "uaaf":
        torch.testing.assert_close(out["w_v"], torch.tensor([0.5]))
    else:
        assert "attention" not in out.keys()
    assert torch.isfinite(policy.loss(fake_batch())["loss"])
