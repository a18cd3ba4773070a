"""BVCF, equation by equation, on hand-computed cases; gradients through the control path."""

import math

import pytest
import torch
from tensordict import TensorDict

from bvcf.data.dataset import previous_actions
from bvcf.envs import COMMAND_HISTORY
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
    torch.testing.assert_close(w_v, torch.tensor([0.5]))
    torch.testing.assert_close(w_c, torch.tensor([0.5]))
    w_v, w_c = uaaf_weights(torch.tensor([3.0]), torch.tensor([1.0]), beta=1.0)
    assert float(w_v) < 0.5 < float(w_c)
    torch.testing.assert_close(w_v, torch.tensor([math.exp(-3) / (math.exp(-3) + math.exp(-1))]))
    sharper, _ = uaaf_weights(torch.tensor([3.0]), torch.tensor([1.0]), beta=4.0)
    assert float(sharper) < float(w_v)


def point_mass_run(control, start_error, delay: int, steps: int = 80):
    """The control branch alone on the nominal discrete plant x[k+1] = x[k] + dt v[k - delay], from rest with
    a fixed target; returns the errors (steps + 1, 3) and V (steps,) it saw."""
    target = torch.zeros(1, 3)
    x = -torch.as_tensor(start_error, dtype=torch.float32)[None]
    queue = [torch.zeros(1, 3)] * delay
    velocity = torch.zeros(1, 3)
    errors, values = [target - x], []
    with torch.no_grad():
        for _ in range(steps):
            out = control(x, velocity, target, torch.zeros(1, 3))
            values.append(float(out.V))
            queue.append(out.v_cmd)
            velocity = queue.pop(0)  # what the arm executes this step, and the velocity measured after it
            x = x + control.dt * velocity
            errors.append(target - x)
    return torch.cat(errors), torch.tensor(values)


@pytest.mark.parametrize("delay", [0, 1, 2])
@pytest.mark.parametrize("start", [(0.002, 0.0, 0.0), (0.08, -0.05, 0.12), (-0.3, 0.01, 0.0)])
def test_the_control_branch_at_its_default_gains_converges_monotonically_under_delay(delay, start):
    """The default branch is designed for two steps of delay, the tasks' ``strong`` level."""
    control = SlidingModeImpedance()
    errors, values = point_mass_run(control, start, delay)
    start_error = errors[0]
    moving = start_error.abs() > 0
    progress = errors[:, moving] * start_error[moving].sign()  # the error left, along the start's sign
    assert bool((progress >= -1e-7).all()), "the error crossed zero: overshoot"
    assert bool((progress[1:] <= progress[:-1] + 1e-7).all()), "the error grew"
    assert float(errors[-1].norm()) < 0.01 * float(start_error.norm())
    assert bool((values[1:] <= values[:-1] * (1 + 1e-5) + 1e-12).all()), "V grew (eq. 4 in discrete form)"


def test_the_gain_designed_for_one_step_of_delay_overshoots_under_two():
    """What designing the gain for the task's delay buys: 0.22, within one step's bound, rings at two steps."""
    control = SlidingModeImpedance(servo_gain=0.22, delay_steps=1)
    errors, _ = point_mass_run(control, (0.05, 0, 0), delay=2, steps=60)
    assert float(errors[:, 0].min()) < -0.001
    from bvcf.model.control import max_servo_gain
    assert max_servo_gain(1) == 0.25 and abs(max_servo_gain(2) - 4 / 27) < 1e-12
    with pytest.raises(ValueError, match="for 2 steps of delay"):
        SlidingModeImpedance(servo_gain=0.22, delay_steps=2)


def test_the_deadbeat_gain_the_branch_used_to_have_oscillates_under_one_step_of_delay():
    class Deadbeat(SlidingModeImpedance):  # u_eq = s / dt in velocity form: the whole error in one step
        def forward(self, x, x_dot, x_d, force_world, visual_correction=None):
            out = super().forward(x, x_dot, x_d, force_world, visual_correction)
            out.v_cmd = (x_d - x) / self.dt - self.dt * (x_d - x) * 0 + out.s * 0 + (x_d - x) * 0 \
                if False else (self.lam * (x_d - x) - self.lam * self.dt * x_dot)
            return out

    errors, _ = point_mass_run(Deadbeat(), (0.05, 0, 0), delay=1, steps=30)
    assert float(errors[:, 0].min()) < -0.01  # what the bound on the servo gain removes


def test_the_wrench_is_rotated_into_the_world_frame_and_small_forces_leave_the_target():
    from bvcf.model.control import contact_force, wrench_to_world

    # the TCP pointing down (x along world x, z along world -z): a 180 degree turn about x, wxyz (0, 1, 0, 0)
    down = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    flange = torch.tensor([[3.0, 4.0, 20.0]])  # N in the flange frame: 20 N along the tool axis
    world = wrench_to_world(flange, down)
    torch.testing.assert_close(world, torch.tensor([[3.0, -4.0, -20.0]]))
    control = SlidingModeImpedance(stiffness=400.0, force_deadband=5.0, max_yield=1.0)
    x, target, still = torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 3)
    e_f, _ = control.sliding_surface(x, still, target, world)
    magnitude = float(world.norm())
    expected = -world * (magnitude - 5.0) / magnitude / 400.0  # e_c = e - K_d^-1 (F beyond the deadband)
    torch.testing.assert_close(e_f, expected, rtol=1e-3, atol=1e-6)
    held = wrench_to_world(torch.tensor([[0.0, 0.0, 4.5]]), down)  # a held object's weight, 4.5 N
    torch.testing.assert_close(contact_force(held, 5.0), torch.zeros(1, 3))
    e_f, _ = control.sliding_surface(x, still, target, held)
    torch.testing.assert_close(e_f, torch.zeros(1, 3))
    pressing = torch.tensor([[0.0, 0.0, 600.0]])  # pressing on the table: the yield stays within its bound
    e_f, _ = SlidingModeImpedance(max_yield=0.005).sliding_surface(x, still, target, pressing)
    assert 0.004 < float(e_f.norm()) <= 0.005


def expert_motion(start_error: float, steps: int = 30, gain: float = 0.5, max_step: float = 0.025):
    """The demonstrations' servo on a point mass (half the remaining error per step, at most 2.5 cm), from
    rest: positions (steps + 1,), and the velocity executed in each step."""
    x, positions, velocities = -start_error, [-start_error], []
    for _ in range(steps):
        step = max(-max_step, min(max_step, gain * (0.0 - x)))
        velocities.append(step / 0.05)
        x += step
        positions.append(x)
    return positions, velocities


def test_the_lyapunov_hinge_is_zero_for_the_experts_own_motion_and_ignores_the_target():
    policy = BVCFPolicy(BVCFConfig())
    for start in (0.003, 0.04, 0.2):
        positions, velocities = expert_motion(start)
        measured = 0.0
        for k, v in enumerate(velocities):
            x = torch.tensor([[positions[k], 0.0, 0.0]])
            target = torch.zeros(1, 3, requires_grad=True)
            step = dict(x=x, x_dot=torch.tensor([[measured, 0.0, 0.0]]), target=target,
                        force_world=torch.zeros(1, 3), correction=torch.zeros(1, 3))
            action = torch.zeros(1, 7)
            action[0, 0] = v * 0.05 / policy.config.pos_scale
            hinge = policy.stability_hinge(step, action)
            assert float(hinge) == 0.0, (start, k, float(hinge))
            measured = v
    # where the hinge is active, its gradient reaches the action, never the target
    step = dict(x=torch.zeros(1, 3), x_dot=torch.zeros(1, 3), target=torch.tensor([[0.1, 0, 0]], requires_grad=True),
                force_world=torch.zeros(1, 3), correction=torch.zeros(1, 3))
    action = torch.zeros(1, 7, requires_grad=True)
    with torch.no_grad():
        action[0, 0] = -1.0  # away from the target
    hinge = policy.stability_hinge(step, action)
    hinge.sum().backward()
    assert float(hinge) > 0 and step["target"].grad is None and float(action.grad[0, 0].abs()) > 0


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
        ft_wrench=torch.randn(b, t, 6, generator=g),
        previous_actions=torch.rand(b, t, COMMAND_HISTORY * 7, generator=g) * 2 - 1, batch_size=[b, t])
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


@pytest.mark.parametrize("switch", ["no_uaaf", "no_gat_tf", "no_graph_attention", "no_temporal_memory", "no_e2e"])
def test_ablation_switches(switch):
    from bvcf.registry import ABLATIONS

    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(**ABLATIONS[switch]))
    out = policy.act(fake_batch(b=1, t=1)["observation"][:, 0])
    if switch == "no_uaaf":
        torch.testing.assert_close(out["w_v"], torch.tensor([0.5]))
    assert ("attention" in out.keys()) == (switch not in ("no_gat_tf", "no_graph_attention"))
    assert hasattr(policy.temporal, "lstm") == (switch not in ("no_gat_tf", "no_temporal_memory"))
    assert torch.isfinite(policy.loss(fake_batch())["loss"])


def _gradients(policy: BVCFPolicy, batch, term: str) -> dict:
    policy.zero_grad()
    policy.loss(batch)[term].backward()
    return {name: p.grad for name, p in policy.named_parameters()}


def _reached(grads: dict, prefix: str) -> bool:
    return any(g is not None and float(g.abs().sum()) > 0 for name, g in grads.items() if name.startswith(prefix))


def test_without_end_to_end_perception_learns_from_its_own_losses_and_control_stops_at_its_features():
    """``no_e2e`` removes only the control path into vision: the keypoint head and its projection still learn
    from the target estimate's error (and the feature maps from the reconstruction), while the action error
    and the Lyapunov hinge no longer reach any visual parameter; with e2e they do."""
    torch.manual_seed(0)
    batch = fake_batch(b=2, t=3)
    batch["target_position"] = torch.randn(2, 3, 3) * 0.05
    e2e, detached = BVCFPolicy(BVCFConfig()), BVCFPolicy(BVCFConfig(e2e=False))
    whole = _gradients(detached, batch, "loss")
    assert _reached(whole, "perception.") and _reached(whole, "target_weights.")
    for name in ("perception.keypoint_logits.weight", "perception.project.0.weight", "target_weights.weight"):
        assert whole[name] is not None and float(whole[name].abs().sum()) > 0, f"{name} learns nothing"
    batch_without_label = batch.exclude("target_position")
    # the control losses alone: no label, no reconstruction
    detached.config.lambda_2 = e2e.config.lambda_2 = 0.0
    assert not _reached(_gradients(detached, batch_without_label, "loss"), "perception.")
    assert _reached(_gradients(e2e, batch_without_label, "loss"), "perception.")


@pytest.mark.parametrize("switch, kept", [("no_graph_attention", "temporal.lstm."),
                                          ("no_temporal_memory", "temporal.attention.")])
def test_each_half_of_gat_tf_learns_without_the_other(switch, kept):
    from bvcf.registry import ABLATIONS

    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(**ABLATIONS[switch]))
    grads = _gradients(policy, fake_batch(b=2, t=3), "loss")
    assert _reached(grads, kept)
    removed = "temporal.attention." if switch == "no_graph_attention" else "temporal.lstm."
    assert not any(name.startswith(removed) for name in grads)


ESTIMATE_OPTIONS = dict(estimate_refinement=True, horizontal_servo=True, relative_estimate=True)


@pytest.mark.parametrize("graph, memory, target_filter, inflight, options", [
    (True, True, False, False, {}), (False, True, False, False, {}), (True, False, False, False, {}),
    (False, False, False, False, {}), (True, True, True, False, {}), (True, True, False, True, {}),
    (True, True, False, False, ESTIMATE_OPTIONS)])
def test_act_step_by_step_equals_the_training_forward_over_the_same_window(graph, memory, target_filter, inflight,
                                                                           options):
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(graph_attention=graph, temporal_memory=memory, target_filter=target_filter,
                                   inflight_commands=inflight, **options)).eval()
    window = fake_batch(b=2, t=5)["observation"]
    with torch.no_grad():
        stepped = torch.stack([policy.act(window[:, k])["action"] for k in range(5)], 1)
        # the commands in flight the training windows read are those act executed, as the dataset builds them
        window["previous_actions"] = torch.stack([previous_actions(row) for row in stepped])
        expected, *_ = policy.forward(window)
    torch.testing.assert_close(stepped, expected, atol=1e-5, rtol=1e-5)


def test_checkpoints_written_with_the_old_fusion_switches_keep_their_fusion():
    from bvcf.registry import method_config, method_label

    assert method_config("bvcf", uaaf=False, static_fusion=False).fusion == "equal"
    assert method_label("bvcf", dict(uaaf=False, static_fusion=False, gat_tf=True, e2e=True)) == "bvcf-no_uaaf"
    assert method_label("bvcf", dict(gat_tf=False)) == "bvcf-no_gat_tf"
    assert method_config("static_attention", uaaf=True, static_fusion=True).fusion == "learned"
    assert method_config("bvcf", uaaf=True, static_fusion=False).fusion == "uncertainty"


def test_the_goal_is_an_input_of_the_joint_node_and_never_the_servos_target():
    """``goal``: the goal reaches the policy through its proprioceptive node; the control branch's target is
    the keypoints' estimate whatever the goal (the carry to it is the task scaffold's)."""
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(goal=True)).eval()
    assert "goal_position" in policy.required_keys
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    obs["goal_position"] = torch.tensor([[0.3, -0.1, 0.02], [-0.2, 0.15, 0.03]])
    with torch.no_grad():
        free = policy._step_features(obs)
        obs["goal_position"] = obs["goal_position"] + 0.1
        moved = policy._step_features(obs)
    torch.testing.assert_close(free["target"], moved["target"])
    assert not torch.allclose(free["nodes"][:, 1], moved["nodes"][:, 1])


def test_compiled_inference_acts_as_the_eager_policy():
    """``compile_inference`` compiles act's per-step graph: the same actions, step after step (the memory too)."""
    torch.manual_seed(0)
    policy = BVCFPolicy().eval()
    frames = fake_batch(b=1, t=3)["observation"][0]
    with torch.no_grad():
        eager = torch.stack([policy.act(frames[k:k + 1])["action"] for k in range(3)])
        policy.reset()
        assert policy.compile_inference()
        compiled = torch.stack([policy.act(frames[k:k + 1])["action"] for k in range(3)])
    torch.testing.assert_close(compiled, eager, atol=1e-5, rtol=1e-5)


def test_the_window_recurrence_of_act_is_the_lstm_from_a_zero_state():
    """``act`` re-runs the last ``memory`` steps at every step from cached input gates; that is the LSTM's own
    output at the window's last step."""
    from bvcf.model.gat_tf import GATTemporalFusion

    torch.manual_seed(0)
    temporal = GATTemporalFusion(64).eval()
    updated = torch.randn(3, 8, 4 * 4 * 16)
    with torch.no_grad():
        expected, _ = temporal.recur(updated)
        cached = torch.stack([temporal.step_input(updated[:, k]) for k in range(8)], 1)
        for length in (1, 8):
            torch.testing.assert_close(temporal.window_output(cached[:, -length:]),
                                       temporal.recur(updated[:, -length:])[0][:, -1], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(temporal.window_output(cached), expected[:, -1], atol=1e-6, rtol=1e-5)
    counts = torch.tensor([1, 5, 8])  # envs reset at different steps: each runs from zero over its own last steps
    with torch.no_grad():
        mixed = temporal.window_output(cached, counts)
        for env, count in enumerate(counts.tolist()):
            torch.testing.assert_close(mixed[env], temporal.recur(updated[env:env + 1, -count:])[0][0, -1],
                                       atol=1e-6, rtol=1e-5)


def test_the_calibrated_uncertainty_ranks_the_estimates_miss_and_a_blank_picture_moves_the_weight_to_control():
    """Sigma_v fitted by its likelihood (only its head learns here): on pictures where the label sits 5 mm from
    the estimate and blank ones where it sits 10 cm away, the variance ranks the miss; a blank wrist picture
    lowers w_v, and the fused target then stays by its prediction."""
    from scipy.stats import spearmanr

    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(target_filter=True))
    clear = fake_batch(b=8, t=2, size=32)
    blank = clear.clone()  # the same arm states, the pictures blanked
    blank["observation"]["rgb"].zero_()
    blank["observation"]["depth"].zero_()
    batch = torch.cat([clear, blank])
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        estimate = policy._perceive(batch["observation"].reshape(-1))["estimate"].reshape(16, 2, 3)
    spread = torch.cat([torch.full((8, 1, 1), 0.005), torch.full((8, 1, 1), 0.1)])
    batch["target_position"] = estimate + spread * torch.randn(16, 2, 3, generator=g)
    optimizer = torch.optim.Adam(policy.estimate_log_var.parameters(), lr=1e-2)
    for _ in range(150):
        optimizer.zero_grad()
        policy.loss(batch)["loss"].backward()
        optimizer.step()
    with torch.no_grad():
        variance = policy._perceive(batch["observation"].reshape(-1))["estimate_log_var"].exp().sum(-1)
        miss = ((estimate - batch["target_position"]) ** 2).sum(-1).reshape(-1)
        assert spearmanr(variance.numpy(), miss.numpy()).statistic > 0.6
        policy.eval()
        seen_clear, seen_blank = clear["observation"][:, 0], blank["observation"][:, 0]
        w_clear = policy.act(seen_clear)["w_v"]
        policy.reset()
        w_blank = policy.act(seen_blank)["w_v"]
        assert bool((w_blank < w_clear).all())
        prior = torch.zeros(8, 3)
        for seen in (seen_clear, seen_blank):
            step = policy._step_features(seen, prior)
            moved = torch.linalg.norm(step["fused_estimate"] - prior, dim=-1)
            torch.testing.assert_close(moved, step["w_v"] * torch.linalg.norm(step["estimate"] - prior, dim=-1))


def test_the_fused_target_is_the_weighted_mean_of_estimate_and_prediction_and_old_checkpoints_keep_theirs():
    from bvcf.checkpoint import saved_policy_fields
    from bvcf.registry import method_config

    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(fusion="equal", target_filter=True)).eval()
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    prior = torch.tensor([[0.1, 0.0, 0.05], [-0.1, 0.2, 0.0]])
    with torch.no_grad():
        step = policy._step_features(obs, prior)
    torch.testing.assert_close(step["fused_estimate"], 0.5 * step["estimate"] + 0.5 * prior)
    unfiltered = BVCFPolicy(BVCFConfig(fusion="equal", target_filter=False)).eval()
    unfiltered.load_state_dict(policy.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(unfiltered._step_features(obs, prior)["fused_estimate"], step["estimate"])
    # a checkpoint saved before these fields existed is rebuilt as it was trained
    old = dict(method="bvcf", policy=dict(fusion="uncertainty", memory=8))
    config = method_config("bvcf", **saved_policy_fields(old))
    assert (config.target_filter, config.calibrated_uncertainty, config.relative_arm) == (False, False, False)
    assert method_config("bvcf").calibrated_uncertainty and method_config("bvcf").relative_arm


def test_joint_dropout_zeroes_the_arm_node_in_training_only():
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(joint_dropout=0.5))
    obs = fake_batch(b=4, t=8)["observation"].reshape(-1)
    joint = policy._step_features(obs)["nodes"][:, 1]
    dropped = (joint.abs().sum(-1) == 0).float().mean()
    assert 0.2 < float(dropped) < 0.8
    policy.eval()
    assert bool((policy._step_features(obs)["nodes"][:, 1].abs().sum(-1) > 0).all())
    with pytest.raises(ValueError, match="joint_dropout"):
        BVCFConfig(joint_dropout=1.0)


def test_the_relative_arm_state_reads_no_absolute_joint_or_height():
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(relative_arm=True)).eval()
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    with torch.no_grad():
        step = policy._step_features(obs)
        moved = obs.clone()
        moved["qpos"][:, :6] += 0.3  # the arm's joints, which tell the absolute height
        torch.testing.assert_close(policy._step_features(moved)["nodes"][:, 1], step["nodes"][:, 1])
        seen = policy._perceive(obs)
        torch.testing.assert_close(seen["arm"][:, :3], (obs["tcp_pose"][:, :3] - seen["estimate"]) * 10.0)
    policy.train()
    assert torch.isfinite(policy.loss(fake_batch())["loss"])


def test_act_reads_the_commands_it_executed_as_the_dataset_records_them():
    """``inflight_commands``: the second step's control node reads the first step's command as the envs received
    it (a wrapper's change included), and a reset forgets them."""
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(inflight_commands=True)).eval()
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    first = policy.act(obs)["action"]
    policy.executed(torch.zeros(2, 7))
    after_zero = policy.act(obs)["action"]
    policy.reset()
    policy.act(obs)
    after_own = policy.act(obs)["action"]
    assert not torch.allclose(after_zero, after_own)  # the executed command, not its own, is read
    policy.reset()
    torch.testing.assert_close(policy.act(obs)["action"], first)
    executed = torch.tensor([[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0], [0.4, 0.5, 0.6, 0.0, 0.0, 0.0, -1.0],
                             [0.7, 0.8, 0.9, 0.0, 0.0, 0.0, -1.0]])
    history = previous_actions(executed)
    torch.testing.assert_close(history[0], torch.zeros(14))
    torch.testing.assert_close(history[2], torch.cat([executed[1], executed[0]]))


def test_a_white_balanced_perception_sees_the_same_under_a_coloured_light_and_a_plain_one_does_not():
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    obs["rgb"] = obs["rgb"] // 2 + 40  # in 40-167, so that a 20% cast neither clips nor rounds much
    cast = (obs["rgb"].float() * torch.tensor([1.2, 1.0, 0.8])).round().to(torch.uint8)
    misses = {}
    for white_balance in (False, True):
        torch.manual_seed(0)
        perception = BVCFPolicy(BVCFConfig(white_balance=white_balance)).perception
        with torch.no_grad():
            seen = [perception(rgb, obs["depth"], obs["intrinsic"], obs["extrinsic"]).features
                    for rgb in (obs["rgb"], cast)]
        misses[white_balance] = float((seen[0] - seen[1]).abs().max() / seen[0].abs().max())
    assert misses[False] > 0.02 and misses[True] < 0.01, misses


def test_the_yaw_servo_turns_by_its_visual_estimate_at_a_gain_within_the_delays_bound():
    """With the scaffold's yaw label (``yaw_period``) the rotation about the vertical is a servo on the visual
    estimate of the turn: the same sign as the expert's law (the TCP's z axis points down), a per-step gain below
    the bound of the delay the branch is designed for, and the same in ``act`` as over a training window."""
    from bvcf.model.control import max_servo_gain
    from bvcf.tasks.experts.pick_place import FEEDBACK_GAIN

    torch.manual_seed(0)
    period, turn = math.pi / 2, 0.3
    policy = BVCFPolicy(BVCFConfig(yaw_period=period)).eval()
    with torch.no_grad():
        for layer in (policy.head[-1], policy.yaw_head.net[-1]):
            layer.weight.zero_()
        policy.head[-1].bias.zero_()
        angle = torch.tensor(turn * 2 * math.pi / period)
        policy.yaw_head.net[-1].bias.copy_(torch.stack([angle.cos(), angle.sin()]))
    gain = float(policy.yaw_gain)
    assert 0 < gain < max_servo_gain(policy.config.delay_steps)
    window = fake_batch(b=2, t=4)["observation"]
    with torch.no_grad():
        stepped = torch.stack([policy.act(window[:, k])["action"] for k in range(4)], 1)
        expected, *_ = policy.forward(window)
    torch.testing.assert_close(stepped, expected, atol=1e-5, rtol=1e-5)
    command = stepped[..., 5]
    torch.testing.assert_close(command, torch.full_like(command, -gain * turn / policy.config.rot_scale))
    assert float(command[0, 0]) * (-FEEDBACK_GAIN * turn) > 0  # the expert turns the same way
    torch.testing.assert_close(stepped[..., 3:5], torch.zeros_like(stepped[..., 3:5]))
    assert BVCFPolicy(BVCFConfig()).yaw_head is None


def test_a_finer_keypoint_grid_has_twice_the_side_and_trains():
    """``keypoint_cell`` 2 gives the keypoints a grid of twice the side over the same image, still centred on
    it, and its perception learns through the policy's loss."""
    batch = fake_batch(b=1, t=1, size=32)
    obs = batch["observation"][:, 0]
    for cell in (4, 2):
        torch.manual_seed(0)
        policy = BVCFPolicy(BVCFConfig(keypoint_cell=cell))
        with torch.no_grad():
            policy.perception.keypoint_logits.weight.zero_()
            policy.perception.keypoint_logits.bias.zero_()
            out = policy.perception(obs["rgb"], obs["depth"], obs["intrinsic"], obs["extrinsic"])
        assert out.probabilities.shape[-1] == (32 // cell) ** 2
        assert out.feature_maps.shape[-1] == 32 // cell
        # uniform maps: every keypoint is the grid's centroid, the image's centre
        torch.testing.assert_close(out.keypoints_pixel, torch.full((1, 16, 2), 16.0))
        policy.loss(fake_batch(b=2, t=2, size=32))["loss"].backward()
        assert policy.perception.trunk[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="keypoint_cell must be one of"):
        BVCFConfig(keypoint_cell=3)


def _fitted_estimate_miss(refinement: bool, label: torch.Tensor, steps: int = 60) -> float:
    """m: the estimate's largest miss of ``label`` on a fixed batch after ``steps`` of Adam on the policy's loss."""
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(estimate_refinement=refinement))
    batch = fake_batch(b=2, t=2, size=32)
    batch["target_position"] = label.expand(2, 2, 3).clone()
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(steps):
        optimizer.zero_grad()
        policy.loss(batch)["loss"].backward()
        optimizer.step()
    with torch.no_grad():
        estimate = policy._perceive(batch["observation"].reshape(4))["estimate"]
    return float((estimate - label).norm(dim=-1).max())


def test_the_refined_estimate_reaches_a_point_in_the_air_that_the_keypoints_mean_cannot():
    """The TCP position that puts a held body on its target lies above every surface the camera sees: the
    keypoints' weighted mean (a convex combination of seen points, at most 0.2 m high here) stays 15 cm below it,
    the refined estimate fits it to a centimetre; and its correction turns with the TCP's heading."""
    label = torch.tensor([0.0, 0.0, 0.35])
    assert _fitted_estimate_miss(False, label) > 0.14
    assert _fitted_estimate_miss(True, label) < 0.01
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(estimate_refinement=True))
    obs = fake_batch(b=1, t=1, size=32)["observation"][:, 0]
    with torch.no_grad():
        policy.estimate_correction[-1].weight.zero_()
        policy.estimate_correction[-1].bias.copy_(torch.tensor([1.0, 0.0, 0.5]))
        ahead = policy._perceive(obs)["estimate"]
        turned = obs.clone()
        turned["tcp_pose"][:, 3:7] = torch.tensor([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])  # a quarter turn
        left = policy._perceive(turned)["estimate"]
    shift = left - ahead  # the 1 cm ahead now points along the other horizontal axis; the 5 mm up stays up
    assert float(shift[0, :2].norm()) == pytest.approx(0.01 * math.sqrt(2), abs=1e-4)
    assert float(shift[0, 2]) == pytest.approx(0.0, abs=1e-6)


def test_with_the_horizontal_servo_the_motion_across_is_the_servos_to_the_estimate_alone():
    """``horizontal_servo``: whatever the head and the learned offset say, the step across is the control
    branch's servo toward the target estimate; without it the head moves the arm across."""
    obs = fake_batch(b=1, t=1, size=32)["observation"]
    across = {}
    for on in (True, False):
        torch.manual_seed(0)
        policy = BVCFPolicy(BVCFConfig(horizontal_servo=on))
        with torch.no_grad():
            before, step, _, _ = policy(obs)
            policy.head[-1].bias[:3] += 0.5
            policy.target_offset[-1].bias += 3.0
            after, _, _, _ = policy(obs)
        across[on] = (after - before)[..., :2].abs().max()
        if on:
            toward = step["estimate"][0, :2] - obs["tcp_pose"][0, 0, :2]
            assert float((before[0, 0, :2] * toward).sum()) > 0  # the servo closes the gap across
    assert float(across[True]) < 1e-6 < float(across[False])


def test_aligned_descent_holds_a_step_down_until_the_servo_is_above_its_target():
    """``aligned_descent``: in closed loop, with the servo's target 5 cm across, a head that says "down" moves the
    arm across and not down; right above the target it descends as it would without the gate; a step up is never
    held. The training loss is the same with or without it (behaviour cloning fits the demonstrator's commands)."""
    obs = fake_batch(b=1, t=1, size=32)["observation"]
    vertical, losses = {}, {}
    for gate in (0.002, 0.0):
        torch.manual_seed(0)
        policy = BVCFPolicy(BVCFConfig(horizontal_servo=True, aligned_descent=gate)).eval()
        with torch.no_grad():
            losses[gate] = float(policy.loss(fake_batch(b=2, t=3, size=32))["loss"])
            estimate = policy._perceive(obs.reshape(1))["estimate"][0]
            for name, across in (("above", 0.0), ("across", 0.05)):
                placed = obs[:, 0].clone()
                placed["tcp_pose"][:, :2] = estimate[:2] + torch.tensor([across, 0.0])
                for sign in (-1.0, 1.0):
                    policy.head[-1].bias[2] = sign * 3.0
                    policy.reset()
                    vertical[gate, name, sign] = float(policy.act(placed)["action"][0, 2])
    assert vertical[0.002, "across", -1.0] == pytest.approx(0.0, abs=1e-6)
    assert vertical[0.0, "across", -1.0] < -0.5
    assert vertical[0.002, "above", -1.0] == pytest.approx(vertical[0.0, "above", -1.0])
    assert vertical[0.002, "above", -1.0] < -0.5
    for name in ("above", "across"):
        assert vertical[0.002, name, 1.0] == pytest.approx(vertical[0.0, name, 1.0])
        assert vertical[0.002, name, 1.0] > 0.5
    assert losses[0.002] == losses[0.0]


def test_the_contact_guard_holds_a_step_down_while_the_wrist_is_pressed():
    """``contact_guard``: in closed loop a head that says "down" does not descend while the wrist feels 100 N
    (a peg pressed onto a rim), descends as without the guard at the deadband's 5 N and below, and a step up is
    never held; the training loss is the same with or without it."""
    obs = fake_batch(b=1, t=1, size=32)["observation"][:, 0]
    vertical, losses = {}, {}
    for guard in (20.0, 0.0):
        torch.manual_seed(0)
        policy = BVCFPolicy(BVCFConfig(contact_guard=guard)).eval()
        with torch.no_grad():
            losses[guard] = float(policy.loss(fake_batch(b=2, t=3, size=32))["loss"])
            for force in (100.0, 5.0):
                pressed = obs.clone()
                pressed["ft_wrench"][:] = torch.tensor([0.0, 0.0, force, 0.0, 0.0, 0.0])
                for sign in (-1.0, 1.0):
                    policy.head[-1].bias[2] = sign * 3.0
                    policy.reset()
                    vertical[guard, force, sign] = float(policy.act(pressed)["action"][0, 2])
    assert vertical[0.0, 100.0, -1.0] < -0.5
    assert abs(vertical[20.0, 100.0, -1.0]) < 1e-6
    assert vertical[20.0, 5.0, -1.0] == pytest.approx(vertical[0.0, 5.0, -1.0])
    for force in (100.0, 5.0):
        assert vertical[20.0, force, 1.0] == pytest.approx(vertical[0.0, force, 1.0])
        assert vertical[20.0, force, 1.0] > 0.5
    assert losses[20.0] == losses[0.0]
    with pytest.raises(ValueError, match="contact_guard must be >= 0"):
        BVCFConfig(contact_guard=-1.0)


def test_the_jam_wiggle_turns_to_and_fro_while_pressed_and_not_otherwise():
    """``jam_wiggle``: pressed at 100 N, the commanded turns about the vertical over a cycle of
    ``JAM_WIGGLE_STEPS`` steps, the third of a press that outlasts the LSTM's window, add up to a to-and-fro of
    about the asked angle either side; at 5 N (within the deadband) the turn is the one without the wiggle; it
    needs the contact guard."""
    import math

    from bvcf.model.policy import JAM_WIGGLE_STEPS

    obs = fake_batch(b=1, t=1, size=32)["observation"][:, 0]
    turns = {}
    for wiggle in (2.0, 0.0):
        torch.manual_seed(0)
        policy = BVCFPolicy(BVCFConfig(contact_guard=20.0, jam_wiggle=wiggle)).eval()
        with torch.no_grad():
            for force in (100.0, 5.0):
                pressed = obs.clone()
                pressed["ft_wrench"][:] = torch.tensor([0.0, 0.0, force, 0.0, 0.0, 0.0])
                policy.reset()
                turns[wiggle, force] = torch.tensor([float(policy.act(pressed)["action"][0, 5])
                                                     for _ in range(3 * JAM_WIGGLE_STEPS)])
    assert 3 * JAM_WIGGLE_STEPS > policy.config.memory  # the cycle outlasts the LSTM's window
    torch.testing.assert_close(turns[2.0, 5.0], turns[0.0, 5.0])
    # the last cycle, pressed all along (rad a step)
    added = (turns[2.0, 100.0] - turns[0.0, 100.0])[-JAM_WIGGLE_STEPS:] * policy.config.rot_scale
    swept = torch.cumsum(added, 0)
    assert math.degrees(float(swept.max() - swept.min())) == pytest.approx(2 * 2.0, rel=0.25)
    assert abs(math.degrees(float(swept[-1]))) < 0.05  # a whole cycle comes back
    with pytest.raises(ValueError, match="give contact_guard"):
        BVCFConfig(jam_wiggle=2.0)


def test_the_relative_estimate_is_untouched_by_a_camera_calibration_error_that_moves_the_absolute_one():
    """A camera whose reported extrinsics are off by 8 mm back-projects every point 8 mm off: the keypoints'
    weighted mean moves with them, the relative estimate (the TCP plus the target's seen offset from keypoints
    that move with it) does not; and its learned offset turns with the TCP's heading."""
    obs = fake_batch(b=1, t=1, size=32)["observation"].reshape(1)
    miscalibrated = obs.clone()
    miscalibrated["extrinsic"][:, :, 3] += torch.tensor([0.008, 0.0, 0.0])
    moved = {}
    for relative in (False, True):
        torch.manual_seed(0)
        policy = BVCFPolicy(BVCFConfig(relative_estimate=relative, estimate_refinement=True))
        with torch.no_grad():
            moved[relative] = float((policy._perceive(miscalibrated)["estimate"]
                                     - policy._perceive(obs)["estimate"]).norm())
    assert moved[False] == pytest.approx(0.008, abs=1e-4)
    assert moved[True] == pytest.approx(0.0, abs=1e-5)  # float32 rounding of 8 mm moves
    policy = BVCFPolicy(BVCFConfig(relative_estimate=True))
    turned = obs.clone()
    turned["tcp_pose"][:, 3:7] = torch.tensor([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])  # a quarter turn
    with torch.no_grad():
        policy.anchor_offset.copy_(torch.tensor([1.0, 0.0, 0.5]))
        shift = policy._perceive(turned)["estimate"] - policy._perceive(obs)["estimate"]
    assert float(shift[0, :2].norm()) == pytest.approx(0.01 * math.sqrt(2), abs=1e-4)
    assert float(shift[0, 2]) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("method", ["bvcf", "dvs"])
def test_a_step_whose_command_is_not_a_label_teaches_its_target_and_not_its_command(method):
    """``action_labelled`` (``bvcf.train --dagger-labels targets``): all True is the loss without it; the
    commands of the steps marked False change nothing, their target labels do; none marked leaves a finite
    loss."""
    from bvcf.registry import build_policy, method_config

    torch.manual_seed(0)
    policy = build_policy(method, method_config(method)).eval()
    batch = fake_batch(b=2, t=3, size=32)
    batch["target_position"] = torch.rand(2, 3, 3) * 0.1
    labelled = torch.ones(2, 3, dtype=torch.bool)
    labelled[1] = False

    def loss(**changes):
        changed = batch.clone()
        for name, value in changes.items():
            changed[name] = value
        with torch.no_grad():
            return float(policy.loss(changed)["loss"])

    plain = loss()
    assert loss(action_labelled=torch.ones(2, 3, dtype=torch.bool)) == pytest.approx(plain, rel=1e-6)
    other_commands = batch["action"].clone()
    other_commands[1] = -other_commands[1]
    other_targets = batch["target_position"].clone()
    other_targets[1] += 0.05
    masked = loss(action_labelled=labelled)
    assert loss(action_labelled=labelled, action=other_commands) == pytest.approx(masked, rel=1e-6)
    assert loss(action=other_commands) != pytest.approx(plain, rel=1e-3)
    assert loss(action_labelled=labelled, target_position=other_targets) != pytest.approx(masked, rel=1e-3)
    assert math.isfinite(loss(action_labelled=torch.zeros(2, 3, dtype=torch.bool)))


def _looking_down(tilt_deg: float = 8.0) -> torch.Tensor:
    """R_wc (3, 3) of an OpenCV camera looking down, tilted forward by ``tilt_deg`` (as the wrist camera)."""
    tilt = math.radians(tilt_deg)
    forward = torch.tensor([math.sin(tilt), 0.0, -math.cos(tilt)], dtype=torch.float64)
    right = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
    return torch.stack([right, torch.linalg.cross(forward, right), forward], 1)


def _turn(axis, degrees: float) -> torch.Tensor:
    from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_matrix

    axis = torch.nn.functional.normalize(torch.tensor(axis, dtype=torch.float64), dim=0)
    return axis_angle_to_matrix(axis * math.radians(degrees))


def _table_depth_mm(rotation_wc: torch.Tensor, centre: torch.Tensor, intrinsic: torch.Tensor, size: int = 64):
    """(1, size, size, 1) int16 depth in mm of a table at z = 0 with a 10 cm box 5 cm high under the camera and a
    near body (a held peg) in the bottom rows, as the camera at ``centre`` with rotation ``rotation_wc`` sees
    them."""
    v, u = torch.meshgrid(torch.arange(size, dtype=torch.float64) + 0.5, torch.arange(size, dtype=torch.float64) + 0.5,
                          indexing="ij")
    rays = torch.stack([(u - intrinsic[0, 2]) / intrinsic[0, 0], (v - intrinsic[1, 2]) / intrinsic[1, 1],
                        torch.ones_like(u)], -1) @ rotation_wc.T  # world directions, camera z = 1
    depth = -centre[2] / rays[..., 2]  # the table
    top = (0.05 - centre[2]) / rays[..., 2]
    hit = centre[:2] + top[..., None] * rays[..., :2]
    on_box = ((hit - centre[:2]).abs() < 0.05).all(-1)
    depth = torch.where(on_box, top, depth)
    depth[-12:, 24:40] = 0.09  # a body held below the camera, nearer than any level surface counted
    depth[::7, ::5] = 0.0  # no return
    return (depth * 1000).round().to(torch.int16)[None, ..., None]


def _extrinsic(rotation_wc: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    rotation_cw = rotation_wc.T
    return torch.cat([rotation_cw, -(rotation_cw @ centre)[:, None]], 1)[None]


def _up_error_deg(extrinsic: torch.Tensor, true_rotation_wc: torch.Tensor) -> float:
    seen = extrinsic[0, :, :3].double() @ torch.tensor([0.0, 0, 1], dtype=torch.float64)
    true = true_rotation_wc.T @ torch.tensor([0.0, 0, 1], dtype=torch.float64)
    return math.degrees(math.acos(float((seen * true).sum().clamp(-1, 1))))


def test_levelling_recovers_the_tilt_of_a_miscalibrated_camera_from_the_table_and_keeps_the_rest():
    """A camera turned by 3 degrees that reports its nominal rotation: the levelled extrinsics put up where the
    true camera has it, to a tenth of a degree (millimetre depth steps, dropouts and a near body included), keep
    the camera's centre and leave the turn about the vertical as reported; with no error they change nothing."""
    from bvcf.model.perception import levelled_extrinsic

    intrinsic = torch.tensor([[57.73, 0, 32], [0, 57.73, 32], [0, 0, 1]], dtype=torch.float64)
    centre = torch.tensor([0.45, 0.02, 0.32], dtype=torch.float64)
    nominal = _looking_down()
    for axis in ([1.0, 0.3, 0.0], [0.2, 1.0, 0.6], [0.0, 0.0, 1.0]):
        true = _turn(axis, 3.0) @ nominal
        depth = _table_depth_mm(true, centre, intrinsic)
        reported = _extrinsic(nominal, centre)
        levelled = levelled_extrinsic(depth, intrinsic[None], reported).double()
        tilt_before = _up_error_deg(reported, true)
        assert _up_error_deg(levelled, true) < 0.1, axis
        turn = levelled[0, :, :3].T @ reported[0, :, :3]  # R_wc' R_cw: the turn levelling made, world frame
        axis_of_turn = torch.stack([turn[2, 1] - turn[1, 2], turn[0, 2] - turn[2, 0], turn[1, 0] - turn[0, 1]])
        assert abs(float(axis_of_turn[2])) < 1e-9, "levelling turns about a horizontal axis only"
        torch.testing.assert_close(-(levelled[0, :, :3].T @ levelled[0, :, 3]), centre)
        if axis == [0.0, 0.0, 1.0]:
            assert tilt_before < 1e-6 and _up_error_deg(levelled, true) < 0.05  # a pure turn about the vertical
        else:
            assert tilt_before > 1.0
    calibrated = _extrinsic(nominal, centre)
    unchanged = levelled_extrinsic(_table_depth_mm(nominal, centre, intrinsic), intrinsic[None], calibrated)
    assert _up_error_deg(unchanged, nominal) < 0.05
    blind = levelled_extrinsic(torch.zeros(1, 64, 64, 1, dtype=torch.int16), intrinsic[None], calibrated)
    torch.testing.assert_close(blind, calibrated)


def test_a_levelled_camera_gives_bvcf_the_estimate_the_true_calibration_gives():
    """``level_camera``: the relative target estimate from a tilted camera's nominal extrinsics is the one its true
    extrinsics give (the tilt turns the seen offset, which no difference of points cancels); without the option it
    is not."""
    intrinsic = torch.tensor([[28.9, 0, 16], [0, 28.9, 16], [0, 0, 1]], dtype=torch.float64)
    centre = torch.tensor([0.45, 0.02, 0.32], dtype=torch.float64)
    nominal, true = _looking_down(), _turn([1.0, 0.4, 0.0], 3.0) @ _looking_down()
    obs = fake_batch(b=1, t=1, size=32)["observation"].reshape(1)
    obs["depth"] = _table_depth_mm(true, centre, intrinsic, size=32)
    obs["intrinsic"] = intrinsic.float()[None]
    reported, truly = obs.clone(), obs.clone()
    reported["extrinsic"] = _extrinsic(nominal, centre).float()
    truly["extrinsic"] = _extrinsic(true, centre).float()

    class TwoKeypoints(torch.nn.Module):  # keypoint 0 on the box top, keypoint 1 on the held body below the camera
        def forward(self, maps):
            logits = torch.full((len(maps), 16, *maps.shape[-2:]), -50.0)
            logits[:, 0, 3, 3] = logits[:, 1, 7, 4] = 50.0
            return logits

    moved = {}
    for level in (False, True):
        torch.manual_seed(0)
        policy = BVCFPolicy(BVCFConfig(relative_estimate=True, level_camera=level))
        policy.perception.keypoint_logits = TwoKeypoints()
        with torch.no_grad():
            for weights, keypoint in ((policy.target_weights, 0), (policy.anchor_weights, 1)):
                weights.weight.zero_()
                weights.bias.fill_(-50.0)
                weights.bias[keypoint] = 50.0
            moved[level] = float((policy._perceive(reported)["estimate"] - policy._perceive(truly)["estimate"]).norm())
    assert moved[False] > 2e-3, moved  # millimetres, where the clearance is one
    assert moved[True] < 0.05 * moved[False], moved
