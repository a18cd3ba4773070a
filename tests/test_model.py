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


@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("start", [(0.002, 0.0, 0.0), (0.08, -0.05, 0.12), (-0.3, 0.01, 0.0)])
def test_the_control_branch_at_its_default_gains_converges_monotonically_under_delay(delay, start):
    control = SlidingModeImpedance()
    errors, values = point_mass_run(control, start, delay)
    start_error = errors[0]
    moving = start_error.abs() > 0
    progress = errors[:, moving] * start_error[moving].sign()  # the error left, along the start's sign
    assert bool((progress >= -1e-7).all()), "the error crossed zero: overshoot"
    assert bool((progress[1:] <= progress[:-1] + 1e-7).all()), "the error grew"
    assert float(errors[-1].norm()) < 0.01 * float(start_error.norm())
    assert bool((values[1:] <= values[:-1] * (1 + 1e-5) + 1e-12).all()), "V grew (eq. 4 in discrete form)"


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


@pytest.mark.parametrize("switch", ["no_uaaf", "no_gat_tf"])
def test_ablation_switches(switch):
    from bvcf.registry import ABLATIONS

    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(**ABLATIONS[switch]))
    out = policy.act(fake_batch(b=1, t=1)["observation"][:, 0])
    if switch == "no_uaaf":
        torch.testing.assert_close(out["w_v"], torch.tensor([0.5]))
    else:
        assert "attention" not in out.keys()
    assert torch.isfinite(policy.loss(fake_batch())["loss"])


def test_without_a_lateral_offset_the_servo_aims_straight_above_the_visual_target():
    torch.manual_seed(0)
    obs = fake_batch(b=3, t=1)["observation"][:, 0]
    for lateral, exact in ((0.0, True), (0.2, False)):
        policy = BVCFPolicy(BVCFConfig(lateral_offset=lateral))
        with torch.no_grad():  # an offset network that asks for a large move in every direction
            policy.target_offset[-1].bias.fill_(3.0)
        step = policy._step_features(obs)
        across = (step["target"] - step["estimate"])[:, :2]
        assert bool((across.abs() < 1e-7).all()) == exact
        assert bool(((step["target"] - step["estimate"])[:, 2] > 0.15).all())  # the height offset stays


@pytest.mark.parametrize("gat_tf", [True, False])
def test_act_step_by_step_equals_the_training_forward_over_the_same_window(gat_tf):
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(gat_tf=gat_tf)).eval()
    window = fake_batch(b=2, t=5)["observation"]
    window["hold_latched"] = torch.zeros(2, 5, dtype=torch.bool)
    window["hold_position"] = torch.zeros(2, 5, 3)
    with torch.no_grad():
        expected, *_ = policy.forward(window)
        policy.reset()
        stepped = [policy.act(window[:, k])["action"] for k in range(5)]
    torch.testing.assert_close(torch.stack(stepped, 1), expected, atol=1e-5, rtol=1e-5)


def test_bvcf_executes_a_binary_gripper_command_when_asked():
    """binary_gripper: the demonstrations open (+1) or close (-1); the output's side of 0 is executed."""
    from bvcf.model.policy import BVCFConfig, BVCFPolicy

    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(binary_gripper=True))
    policy.eval()
    obs = fake_batch(b=4, t=1)["observation"][:, 0]
    with torch.no_grad():
        policy.head[-1].bias[6] = 0.3  # a raw output of about tanh(0.3) = 0.29 ...
        policy.head[-1].weight[6] = 0.0
    policy.reset()
    gripper = policy.act(obs)["action"][:, 6]
    assert gripper.tolist() == [1.0] * 4  # ... is executed as open
    with torch.no_grad():
        policy.head[-1].bias[6] = -0.3
    policy.reset()
    assert policy.act(obs)["action"][:, 6].tolist() == [-1.0] * 4


def test_the_yaw_servo_turns_by_the_experts_law_on_its_estimate_and_learns_the_recorded_turn():
    """With ``yaw_servo_period`` the rotation about the vertical is FEEDBACK_GAIN of the estimated turn per step
    (what the expert commands from the true one), and the loss fits the estimate to ``target_yaw_error``."""
    import math

    from bvcf.model.policy import BVCFConfig, BVCFPolicy

    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(yaw_servo_period=math.pi / 2)).eval()
    turn = 0.1  # rad
    with torch.no_grad():
        policy.yaw_head.weight.zero_()
        policy.yaw_head.bias.copy_(torch.tensor([math.cos(4 * turn), math.sin(4 * turn)]))
        policy.head[-1].weight[5] = 0.0
        policy.head[-1].bias[5] = 0.0
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    policy.reset()
    rotation = policy.act(obs)["action"][:, 5]
    torch.testing.assert_close(rotation, torch.full((2,), -0.5 * turn / 0.1))  # the TCP's z axis points down
    batch = fake_batch(b=2, t=3)
    policy.train()
    batch["target_yaw_error"] = torch.full((2, 3), turn)
    fitted = float(policy.loss(batch)["loss_task"])
    batch["target_yaw_error"] = torch.full((2, 3), -turn)
    assert float(policy.loss(batch)["loss_task"]) > fitted + 0.2  # a wrong estimate costs
    assert BVCFPolicy(BVCFConfig()).yaw_head is None  # off by default: the grasp checkpoints keep their weights


def test_checkpoints_written_with_the_old_fusion_switches_keep_their_fusion():
    from bvcf.registry import method_config, method_label

    assert method_config("bvcf", uaaf=False, static_fusion=False).fusion == "equal"
    assert method_label("bvcf", dict(uaaf=False, static_fusion=False, gat_tf=True, e2e=True)) == "bvcf-no_uaaf"
    assert method_config("static_attention", uaaf=True, static_fusion=True).fusion == "learned"
    assert method_config("bvcf", uaaf=True, static_fusion=False).fusion == "uncertainty"


def test_the_refined_target_is_the_world_estimate_plus_a_correction_in_the_tcps_heading_frame():
    """With ``refine_target`` the servo aims straight at the keypoints' estimate plus the head's correction,
    which is expressed along the TCP's heading (the camera turns with it), and a miss costs millimetres."""
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(refine_target=True)).eval()
    batch = fake_batch(b=2, t=1)
    obs = batch["observation"][:, 0]
    heading = 0.7  # rad: the TCP (z down) turned about the vertical
    obs["tcp_pose"][:, 3:] = torch.tensor([0.0, math.cos(heading / 2), math.sin(heading / 2), 0.0])
    with torch.no_grad():
        policy.refine_head[-1].weight.zero_()
        policy.refine_head[-1].bias.zero_()
        plain = policy._step_features(obs)
        policy.refine_head[-1].bias.copy_(torch.tensor([0.5, 0.0]))  # 5 mm ahead along the heading
        refined = policy._step_features(obs)
    shift = torch.tensor([0.005 * math.cos(heading), 0.005 * math.sin(heading), 0.0]).expand(2, 3)
    torch.testing.assert_close(refined["estimate"] - plain["estimate"], shift)
    torch.testing.assert_close(refined["target"][:, :2], refined["estimate"][:, :2])  # no learned lateral offset
    assert refined["correction"][:, :2].abs().max() == 0  # nor eq. 11's visual term across
    with torch.no_grad():
        policy.head[-1].bias[:3] = 2.0
    v_cmd = refined["ctrl"].v_cmd[:, None]
    action = policy._action(policy.head(torch.zeros(2, 1, policy.head[0].in_features)), v_cmd, None)
    torch.testing.assert_close(action[..., :2], (v_cmd[..., :2] * 0.05 / 0.1).clamp(-1, 1))  # the servo's alone

    with torch.no_grad():
        estimate = policy._step_features(batch["observation"].reshape(-1))["estimate"].reshape(2, 1, 3)
    batch["target_position"] = estimate + torch.tensor([0.03, 0.0, 0.0])  # the hole: not what the TCP aims at

    def miss_cost(miss):
        batch["held_target_position"] = estimate + torch.tensor([miss, 0.0, 0.0])  # where the TCP puts the peg in
        with torch.no_grad():
            return float(policy.loss(batch)["loss_task"])

    rise = miss_cost(0.01) - miss_cost(0.0)  # 1 cm off
    torch.testing.assert_close(rise, 0.01 + 0.01 * (10 - 0.5) / 2, atol=1e-4, rtol=0)  # dm-scale L2 + mm Huber
    assert BVCFPolicy(BVCFConfig()).refine_head is None  # off by default


def test_with_a_goal_the_latched_arm_carries_the_object_to_the_goal_after_the_jaws_close():
    """``goal``: latched, the target is the latch point while the jaws close, then the goal's horizontal
    position at the learned carry height above the latch point; unlatched, the goal changes nothing of the
    target (the keypoints' object) and reaches the policy through its proprioceptive node."""
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(goal=True, hold_latch=True)).eval()
    assert "goal_position" in policy.required_keys
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    obs["goal_position"] = torch.tensor([[0.3, -0.1, 0.02], [-0.2, 0.15, 0.03]])
    point = torch.tensor([[0.05, 0.02, 0.03], [0.0, -0.04, 0.02]])
    obs["hold_latched"], obs["hold_position"] = torch.ones(2, dtype=torch.bool), point
    with torch.no_grad():
        obs["hold_steps"] = torch.full((2,), policy.config.hold_wait - 1)
        torch.testing.assert_close(policy._step_features(obs)["target"], point)  # the jaws are closing
        obs["hold_steps"] = torch.full((2,), policy.config.hold_wait)
        target = policy._step_features(obs)["target"]
    torch.testing.assert_close(target[:, :2], obs["goal_position"][:, :2])
    assert ((target[:, 2] - point[:, 2]) > 0.05).all()  # carried high at first (12 cm at initialisation)
    obs["hold_latched"] = torch.zeros(2, dtype=torch.bool)
    with torch.no_grad():
        free = policy._step_features(obs)
        obs["goal_position"] = obs["goal_position"] + 0.1
        moved = policy._step_features(obs)
    torch.testing.assert_close(free["target"], moved["target"])
    assert not torch.allclose(free["nodes"][:, 1], moved["nodes"][:, 1])


def test_close_to_the_target_act_servoes_to_the_estimate_it_made_from_higher_up():
    """``approach_anchor``: below the anchor height the target estimate is the last one made from above it;
    closing the gripper drops the anchor, so after a release close up the current estimate is used."""
    torch.manual_seed(0)
    frames = fake_batch(b=1, t=3)["observation"][0]
    policy = BVCFPolicy(BVCFConfig(approach_anchor=0.07)).eval()
    with torch.no_grad():
        estimates = [policy._step_features(frames[k:k + 1])["estimate"] for k in range(3)]
        policy.head[-1].weight[6] = 0.0

        def act(k, height, gripper):  # frame k, the TCP that high above the first frame's estimate
            obs = frames[k:k + 1].clone()
            obs["tcp_pose"][0, :3] = estimates[0][0] + torch.tensor([0.0, 0.0, height])
            policy.head[-1].bias[6] = gripper
            return policy.act(obs)["visual_target"]

        torch.testing.assert_close(act(0, 0.2, 10.0), estimates[0])  # from above: the current estimate
        torch.testing.assert_close(act(1, 0.03, -10.0), estimates[0])  # close up: the one from above
        torch.testing.assert_close(act(2, 0.03, 10.0), estimates[2])  # the jaws closed: anchor dropped
        torch.testing.assert_close(act(1, 0.03, 10.0), estimates[1])  # released close up: no anchor yet
        policy.config.approach_anchor = 0.0
        policy.reset()
        act(0, 0.2, 10.0)
        torch.testing.assert_close(act(1, 0.03, 10.0), estimates[1])  # off: always the current estimate
    assert not torch.allclose(estimates[0], estimates[1])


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


def test_keypoints_near_the_goal_can_be_weighted_out_of_the_target_estimate():
    """``goal_keypoints``: a keypoint's weight in the object estimate depends on its distance to the goal
    (the goal's marker is never where the object is picked); no effect until trained."""
    torch.manual_seed(0)
    policy = BVCFPolicy(BVCFConfig(goal=True, goal_keypoints=True)).eval()
    obs = fake_batch(b=1, t=1)["observation"][:, 0]
    with torch.no_grad():
        per = policy.perception(obs["rgb"], obs["depth"], obs["intrinsic"], obs["extrinsic"])
        weights = torch.softmax(policy.target_weights(per.features), -1)[0]
        marked = int(weights.argmax())  # the keypoint the estimate leans on most: put the goal there
        obs["goal_position"] = per.keypoints_world[:, marked].clone()
        plain = policy._step_features(obs)["estimate"]
        torch.testing.assert_close(plain, (weights[:, None] * per.keypoints_world[0]).sum(0, keepdim=True))
        # as if learned: within 5 cm of the goal (0.5 dm) the logit falls, elsewhere nothing changes
        policy.goal_keypoint[0].weight.fill_(-1.0)
        policy.goal_keypoint[0].bias.fill_(0.5)
        policy.goal_keypoint[-1].weight.fill_(-10.0)
        shifted = policy._step_features(obs)["estimate"]
    gap = lambda e: float(torch.linalg.norm(e[0, :2] - obs["goal_position"][0, :2]))  # noqa: E731
    assert gap(shifted) > gap(plain)  # the estimate moved away from the keypoint at the goal
    assert BVCFPolicy(BVCFConfig(goal=True)).goal_keypoint is None  # off unless asked (older checkpoints)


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
