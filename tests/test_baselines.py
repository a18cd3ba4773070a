"""The baselines behind the policy interface: they learn on a tiny dataset and act with BVCF's action layout."""

import pytest
import torch
from tensordict import TensorDict
from test_model import fake_batch

from bvcf.baselines.vla_fusion import conv_stem
from bvcf.registry import METHODS, build_policy, method_config

LEARNED = ["static_attention", "dvs", "diffusion_policy", "vla_fusion"]
IMAGE_SIZE = {"diffusion_policy": 64}
"""the side of a method's test pictures where 32 px is too small for it (Diffusion Policy's ResNet-18)"""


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
    batch = fake_batch(b=2, t=policy.window or 3, size=IMAGE_SIZE.get(method, 32))
    batch["action"] = 0.5 * batch["action"][:, :1].expand_as(batch["action"]).clone()  # one chunk per sample
    # the denoising loss is noisy (random noise and diffusion step per sample): more steps, longer means
    steps, span = (300, 50) if method == "diffusion_policy" else (60, 5)
    losses = overfit(policy, batch, steps=steps)
    first, last = sum(losses[:span]) / span, sum(losses[-span:]) / span
    assert last < 0.7 * first, losses[::10]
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


def test_diffusion_policy_samples_finite_actions_inside_the_bounds_and_replans_every_action_horizon():
    from tensordict import TensorDict

    torch.manual_seed(0)
    policy = build_policy("diffusion_policy", method_config("diffusion_policy", inference_steps=5))
    c = policy.config
    steps = TensorDict(action=torch.rand(50, 7) * 0.4 - 0.2,
                       observation=fake_batch(b=50, t=1, size=64)["observation"][:, 0], batch_size=[50])
    steps["action"][:, 3:5] = 0.0  # dimensions the demonstrations never move
    policy.fit_to_data(steps)
    obs = fake_batch(b=3, t=c.obs_horizon, size=64)["observation"]
    chunk = policy.sample(obs, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (3, c.pred_horizon, 7) and bool(torch.isfinite(chunk).all())
    assert bool((chunk >= policy.action_low - 1e-6).all() and (chunk <= policy.action_high + 1e-6).all())
    assert bool((chunk.abs() <= 1).all())

    calls = []
    original = policy.sample
    policy.sample = lambda window, **kw: calls.append(window.batch_size[0]) or original(window, **kw)
    policy.reset()
    step_obs = fake_batch(b=3, t=1, size=64)["observation"][:, 0]
    actions = [policy.act(step_obs)["action"] for _ in range(c.action_horizon + 1)]
    assert calls == [3, 3] and all(a.shape == (3, 7) for a in actions)
    policy.reset(torch.tensor([1]))  # one env starts over: only it samples at the next step
    policy.act(step_obs)
    assert calls == [3, 3, 1]


def test_a_diffusion_policy_episode_depends_on_its_own_observations_not_on_what_ran_before():
    """The sampler's noise restarts with each env's episode: an episode after other sampling, or beside
    another env, is sampled from the same noise as one run first and alone (a seed fixes the episode)."""
    torch.manual_seed(0)
    policy = build_policy("diffusion_policy", method_config("diffusion_policy", inference_steps=2))
    steps = fake_batch(b=2, t=2 * policy.config.action_horizon + 1, size=64)["observation"]

    def episode(rows: slice) -> torch.Tensor:
        policy.reset()
        return torch.stack([policy.act(steps[rows, k])["action"] for k in range(steps.shape[1])], 1)

    first = episode(slice(1, 2))
    torch.randn(1000)  # whatever else draws from the global generator in between
    assert torch.equal(episode(slice(1, 2)), first)
    beside = episode(slice(0, 2))  # the same env as row 1 of two
    torch.testing.assert_close(beside[1:], first, rtol=0, atol=1e-5)
    assert not torch.allclose(beside[0], beside[1], atol=1e-3)  # the rows differ where their pictures do


def test_diffusion_policy_trains_by_the_reference_recipe_unless_told_otherwise():
    from bvcf.train import TrainConfig, with_task_budget

    recipe = with_task_budget(TrainConfig(method="diffusion_policy"))
    assert (recipe.lr, recipe.batch_size) == (1e-4, 64)
    assert (with_task_budget(TrainConfig()).lr, with_task_budget(TrainConfig()).batch_size) == (3e-4, 16)
    told = with_task_budget(TrainConfig(method="diffusion_policy", lr=3e-4, batch_size=8))
    assert (told.lr, told.batch_size) == (3e-4, 8)
    torch.manual_seed(0)
    policy = build_policy("diffusion_policy", method_config("diffusion_policy"))
    optimizer = policy.optimizer(1e-4)
    assert isinstance(optimizer, torch.optim.AdamW)
    group = optimizer.param_groups[0]
    assert group["betas"] == (0.95, 0.999) and group["weight_decay"] == 1e-6
    assert not any(p is q for p in group["params"] for q in policy.ema.parameters())  # the EMA is not trained
    # the EMA's warm-up: the first update copies the live weights, later ones keep more and more of the average
    decays = [policy.ema_decay_after(step) for step in (0, 1, 10, 1000, 10**7)]
    assert decays[0] == 0.0 and decays == sorted(decays) and decays[-1] == policy.config.ema_decay == 0.9999
    with torch.no_grad():
        for p in policy.denoiser.parameters():
            p.add_(1.0)
    policy.after_optimizer_step(0)
    for ema, live in zip(policy.ema["denoiser"].parameters(), policy.denoiser.parameters()):
        torch.testing.assert_close(ema, live)


def test_diffusion_policy_resnet_refuses_a_picture_too_small_to_see_naming_what_to_do():
    policy = build_policy("diffusion_policy", method_config("diffusion_policy"))
    with pytest.raises(ValueError, match=r"32 x 32 image .* --image-encoder small"):
        policy.loss(fake_batch(b=1, t=policy.window, size=32))
    small = build_policy("diffusion_policy", method_config("diffusion_policy", encoder="small"))
    assert torch.isfinite(small.loss(fake_batch(b=1, t=small.window, size=32))["loss"])


def test_a_diffusion_policy_checkpoint_from_before_the_recipe_keeps_its_encoder_and_its_constant_ema():
    import dataclasses

    from bvcf.baselines.diffusion_policy import DiffusionPolicyConfig
    from bvcf.checkpoint import saved_policy_fields

    torch.manual_seed(0)
    before = dataclasses.asdict(DiffusionPolicyConfig(encoder="small", ema_decay=0.995, ema_power=None))
    for name in ("encoder", "encoder_width", "ema_power", "white_balance"):  # the fields it did not have
        before.pop(name)
    written = build_policy("diffusion_policy", method_config("diffusion_policy", encoder="small", ema_decay=0.995,
                                                             ema_power=None))
    fields = saved_policy_fields(dict(method="diffusion_policy", policy=before))
    loaded = build_policy("diffusion_policy", method_config("diffusion_policy", **fields))
    loaded.load_state_dict(written.state_dict())
    assert loaded.config.encoder == "small" and loaded.ema_decay_after(0) == loaded.ema_decay_after(10**6) == 0.995


def _recorded_episode(length: int):
    """An episode whose observation carries its step (qpos[0] = t) and whose action is unique per step."""
    from tensordict import TensorDict

    obs = fake_batch(b=1, t=length, size=64)["observation"][0]
    obs["qpos"][:, 0] = torch.arange(length, dtype=torch.float32)
    action = torch.zeros(length, 7)
    action[:, 0] = torch.arange(length) / 100.0
    return TensorDict(observation=obs, action=action, episode=torch.zeros(length, dtype=torch.long),
                      step=torch.arange(length), batch_size=[length])


def test_diffusion_policy_executes_the_action_of_the_current_step():
    """The chunk it regresses to in training, replayed by act: each step executes the recorded action of that
    step (not the next one's)."""
    from bvcf.data.dataset import pad_episodes

    policy = build_policy("diffusion_policy", method_config("diffusion_policy", inference_steps=2))
    c = policy.config
    length = 40
    episode = _recorded_episode(length)
    padded = pad_episodes(episode, *policy.padding)
    before = policy.padding[0]

    def oracle(window, **kwargs):  # the training target of the window whose last observation is now
        now = int(window["qpos"][0, -1, 0])
        start = now - (c.obs_horizon - 1) + before  # that window's first row in the padded episode
        _, chunk = policy.chunk_target(padded[start: start + policy.window][None])
        return chunk

    policy.sample = oracle
    policy.reset()
    for t in range(length):
        obs = episode["observation"][t: t + 1]
        executed = policy.act(obs)["action"]
        torch.testing.assert_close(executed, episode["action"][t: t + 1])


def test_diffusion_policy_windows_reach_every_step_after_padding():
    from bvcf.data.dataset import pad_episodes

    policy = build_policy("diffusion_policy", method_config("diffusion_policy"))
    c = policy.config
    episode = _recorded_episode(20)
    padded = pad_episodes(episode, *policy.padding)
    assert len(padded) == 20 + sum(policy.padding)
    assert bool(padded["padded"][: policy.padding[0]].all()) and bool(padded["padded"][-policy.padding[1]:].all())
    currents = {int(padded["observation"]["qpos"][s + c.obs_horizon - 1, 0])
                for s in range(len(padded) - policy.window + 1) if not padded["padded"][s + c.obs_horizon - 1]}
    assert currents == set(range(20))  # the last steps (lift and hold) are trained on too
    unpadded = {s + c.obs_horizon - 1 for s in range(20 - policy.window + 1)}
    assert max(unpadded) < 19 - c.action_horizon  # without padding the last steps were never the current one


def test_vla_action_tokenizer_round_trips_to_within_half_a_bin():
    from bvcf.baselines.vla_fusion import ActionTokenizer

    torch.manual_seed(0)
    actions = torch.randn(2000, 7) * torch.tensor([0.05, 0.05, 0.2, 0.0, 0.0, 0.5, 1.0])
    tokenizer = ActionTokenizer(7, 256)
    tokenizer.fit(actions)
    inside = actions.clamp(tokenizer.low, tokenizer.high)
    tokens = tokenizer.encode(inside)
    assert int(tokens.min()) >= 0 and int(tokens.max()) <= 255
    error = (tokenizer.decode(tokens) - inside).abs()
    assert bool((error <= tokenizer.width / 2 + 1e-6).all())
    # the range is the 1st-99th percentile: 2% of the samples fall outside, into the end bins
    outside = ((actions < tokenizer.low) | (actions > tokenizer.high)).float().mean(0)
    assert float(outside[2]) == pytest.approx(0.02, abs=0.005)
    assert set(tokenizer.encode(actions[actions[:, 2] > tokenizer.high[2]])[:, 2].tolist()) == {255}


def test_vla_uses_the_task_instruction_embedding():
    from bvcf.baselines.vla_fusion import encode_instruction

    grasp, peg = encode_instruction("pick up the object"), encode_instruction("insert the peg into the hole")
    assert grasp.shape == (384,) and not torch.allclose(grasp, peg)
    policy = build_policy("vla_fusion", method_config("vla_fusion", instruction="insert the peg into the hole"))
    torch.testing.assert_close(policy.instruction_embedding, peg)


def test_ibvs_drives_point_features_exponentially_to_the_desired_ones():
    import numpy as np

    from bvcf.baselines.ibvs import ibvs_twist

    points = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])

    def features(camera_position, camera_yaw):
        c, s = np.cos(camera_yaw), np.sin(camera_yaw)
        # camera looking down (its z along world -z), turned by camera_yaw about the vertical
        rotation = np.array([[c, -s, 0], [-s, -c, 0], [0, 0, -1.0]])  # world -> camera
        local = (points - camera_position) @ rotation.T
        return local[:, :2] / local[:, 2:3], local[:, 2], rotation

    desired, _, _ = features(np.array([0.0, 0.0, 0.3]), 0.0)
    position, yaw, gain, dt = np.array([0.04, -0.03, 0.45]), 0.3, 2.0, 0.01
    errors = []
    for _ in range(300):
        s, depth, rotation = features(position, yaw)
        errors.append(np.abs(s - desired).mean())
        twist = ibvs_twist(s, desired, depth, gain)
        position = position + rotation.T @ twist[:3] * dt
        yaw = yaw - (rotation.T @ twist[3:])[2] * dt  # the camera frame's z points down
    errors = np.array(errors)
    assert errors[-1] < 0.01 * errors[0]
    assert np.all(np.diff(errors) < 0)  # monotone
    rate = -np.polyfit(np.arange(100, 300) * dt, np.log(errors[100:]), 1)[0]
    assert rate == pytest.approx(gain, rel=0.1)  # e(t) = e(0) exp(-lambda t) once close


def test_ibvs_grasps_from_the_wrist_camera_and_has_nothing_to_train(tmp_path):
    from bvcf.envs import ManiSkillTorchRLEnv
    from bvcf.rollout import run_episode
    from bvcf.train import TrainConfig, train

    env = ManiSkillTorchRLEnv("UR5eGrasp-v1", camera_size=64, seed=100_000)
    policy = build_policy("ibvs", method_config("ibvs", task="UR5eGrasp-v1"))
    success, _, _ = run_episode(env, policy, 100_000)
    env.close()
    assert success
    with pytest.raises(ValueError, match="nothing to train"):
        train(TrainConfig(method="ibvs", run_dir=tmp_path))


def test_every_registered_method_is_a_policy_that_declares_the_interface():
    import dataclasses

    from bvcf.policy_interface import Policy, register_policy
    from bvcf.registry import METHODS, is_trainable, learns_online

    for name, (config_class, cls) in METHODS.items():
        assert issubclass(cls, Policy) and dataclasses.is_dataclass(config_class), name
        assert cls.learns in ("offline", "online", "none"), name
        assert is_trainable(name) == (cls.learns != "none") and learns_online(name) == (cls.learns == "online")
    assert METHODS["ibvs"][1].learns == "none" and METHODS["rl_ppo"][1].learns == "online"
    assert METHODS["static_attention"][1].name == "bvcf"  # one class, two registered configs
    with pytest.raises(TypeError, match="not a bvcf.policy_interface.Policy"):
        register_policy("plain", object)(type("Plain", (), {}))
    with pytest.raises(ValueError, match="registered already"):
        register_policy("dvs", object)(type("Another", (Policy,), {}))


def test_the_shared_image_encoder_keeps_where_a_feature_is():
    from bvcf.layers import SpatialSoftArgmax, conv_encoder

    maps = torch.full((1, 1, 8, 8), -20.0)
    maps[0, 0, 1, 6] = 20.0  # one bright cell: row 1 (near the top), column 6 (right)
    x, y = SpatialSoftArgmax()(maps)[0].tolist()
    assert x == pytest.approx(-1 + 2 * 6 / 7, abs=1e-3) and y == pytest.approx(-1 + 2 * 1 / 7, abs=1e-3)
    torch.manual_seed(0)
    encoder = conv_encoder(8)
    image = torch.zeros(2, 4, 32, 32)
    image[0, :, 4:8, 4:8] = 1.0  # the same blob in two places
    image[1, :, 24:28, 24:28] = 1.0
    features = encoder(image)
    assert features.shape == (2, 16) and not torch.allclose(features[0], features[1], atol=1e-3)


def test_vla_executes_its_chunk_then_predicts_again_and_learns_it_from_the_window():
    torch.manual_seed(0)
    policy = build_policy("vla_fusion", method_config("vla_fusion", chunk=4))
    assert (policy.window, policy.supervised_steps, policy.replan_every, policy.padding) == (4, 1, 4, (0, 3))
    calls = []
    original = policy.logits
    policy.logits = lambda obs, **kw: calls.append(obs.batch_size[0]) or original(obs, **kw)
    obs = fake_batch(b=3, t=1)["observation"][:, 0]
    policy.reset()
    first = [policy.act(obs) for _ in range(5)]
    assert calls == [3, 3]  # one prediction serves 4 steps
    policy.reset(torch.tensor([1]))  # one env starts over: only it predicts at its next step
    policy.act(obs)
    assert calls == [3, 3, 1]
    executed = torch.stack([out["action"] for out in first[:4]], 1)  # (3, 4, 7)
    with torch.no_grad():
        predicted = policy.tokenizer.decode(original(obs).argmax(-1).view(3, 4, 7)).clamp(-1, 1)
    torch.testing.assert_close(executed, predicted)  # the steps execute the one prediction's chunk in order
    # the chunk's tokens are the window's actions from its first step on
    batch = fake_batch(b=2, t=4)
    target = policy.tokenizer.encode(batch["action"]).flatten(1)
    loss = policy.loss(batch)
    logits = original(batch["observation"][:, 0])
    assert logits.shape == (2, 4 * 7, policy.config.bins) and target.shape == (2, 28)
    assert torch.isfinite(loss["loss"])


def test_vla_with_the_l1_head_regresses_continuous_actions_between_the_bins():
    """OpenVLA-OFT's head: each action query regresses its action under an L1 loss, so the executed action is
    not a bin's centre, and the chunks of a tiny dataset are fitted."""
    torch.manual_seed(0)
    policy = build_policy("vla_fusion", method_config("vla_fusion", chunk=4, action_head="l1", state_dropout=0.0))
    batch = fake_batch(b=2, t=4)
    policy.fit_to_data(TensorDict(action=batch["action"].flatten(0, 1),
                                  observation=batch["observation"].flatten(0, 1), batch_size=[8]))
    tokenizer = policy.tokenizer
    torch.testing.assert_close(tokenizer.from_unit(tokenizer.to_unit(batch["action"])), batch["action"])
    losses = overfit(policy, batch, steps=150)
    assert losses[-1] < 0.3 * losses[0], losses[::15]
    assert "token_accuracy" not in policy.loss(batch).keys()
    policy.reset()
    executed = torch.stack([policy.act(batch["observation"][:, 0])["action"] for _ in range(4)], 1)
    labels = batch["action"].clamp(-1, 1)
    miss, mean_miss = (executed - labels).abs().mean(), (labels.mean((0, 1)) - labels).abs().mean()
    assert float(miss) < 0.3 * float(mean_miss)  # the chunks are fitted, not their average
    centres = tokenizer.decode(tokenizer.encode(executed))
    assert float((executed - centres).abs().max()) > 1e-3  # values between the bins' centres
    with pytest.raises(ValueError, match="action_head must be one of bins, l1"):
        build_policy("vla_fusion", method_config("vla_fusion", action_head="softmax"))


def test_vla_conv_patch_encoder_gives_one_local_token_a_patch_and_trains():
    """The convolutional stem tokenizes like ViT's patches: one token per ``patch`` x ``patch`` cell, the cell
    where the picture changes answering most, so that a token says where in the picture a thing is (GroupNorm's
    statistics over the whole picture move the others a little)."""
    torch.manual_seed(0)
    stem = conv_stem(64, 8)
    picture = torch.randn(1, 4, 64, 64)
    changed = picture.clone()
    changed[..., :8, :8] += 5.0  # the top-left cell only
    moved = (stem(changed) - stem(picture)).abs().amax(1)[0]  # (8, 8)
    assert moved.shape == (8, 8)
    far = torch.cat([moved[3:, :].flatten(), moved[:3, 3:].flatten()])
    assert float(moved[0, 0]) > 3 * float(far.max())
    with pytest.raises(ValueError, match="power of 2, got 6"):
        conv_stem(64, 6)
    policy = build_policy("vla_fusion", method_config("vla_fusion", chunk=4, action_head="l1", state_dropout=0.0,
                                                      patch_encoder="conv"))
    batch = fake_batch(b=2, t=4)
    policy.fit_to_data(TensorDict(action=batch["action"].flatten(0, 1),
                                  observation=batch["observation"].flatten(0, 1), batch_size=[8]))
    losses = overfit(policy, batch, steps=150)
    assert losses[-1] < 0.3 * losses[0], losses[::15]
    with pytest.raises(ValueError, match="patch_encoder must be one of linear, conv"):
        build_policy("vla_fusion", method_config("vla_fusion", patch_encoder="resnet"))


def test_vla_state_dropout_hides_the_state_from_a_share_of_the_samples_and_learns_the_absent_token():
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    moved = obs.clone()
    moved["qpos"] = moved["qpos"] + 1.0
    torch.manual_seed(0)
    policy = build_policy("vla_fusion", method_config("vla_fusion"))
    hidden = torch.ones(2, dtype=torch.bool)
    torch.testing.assert_close(policy.logits(moved, drop_state=hidden), policy.logits(obs, drop_state=hidden))
    assert not torch.allclose(policy.logits(moved), policy.logits(obs))
    policy.loss(fake_batch(b=8, t=policy.window))["loss"].backward()
    assert float(policy.absent_state.grad.abs().sum()) > 0  # some of the 8 samples went without their state
    with pytest.raises(ValueError, match="state_dropout"):
        build_policy("vla_fusion", method_config("vla_fusion", state_dropout=1.0))


def test_a_vla_checkpoint_from_before_the_chunks_acts_one_action_a_step():
    import dataclasses

    from bvcf.baselines.vla_fusion import VLAFusionConfig
    from bvcf.checkpoint import saved_policy_fields

    torch.manual_seed(0)
    written = build_policy("vla_fusion", method_config("vla_fusion", chunk=1, state_dropout=0.0))
    before = dataclasses.asdict(VLAFusionConfig())
    for name in ("chunk", "state_dropout", "white_balance"):  # the fields it did not have
        before.pop(name)
    loaded = build_policy("vla_fusion", method_config(
        "vla_fusion", **saved_policy_fields(dict(method="vla_fusion", policy=before))))
    loaded.load_state_dict(written.state_dict())
    assert (loaded.window, loaded.supervised_steps, loaded.replan_every) == (None, None, 1)
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    torch.testing.assert_close(loaded.act(obs)["action"], written.act(obs)["action"])


def test_vla_reads_the_robot_state_by_default_and_not_without_the_state_token():
    obs = fake_batch(b=2, t=1)["observation"][:, 0]
    moved = obs.clone()
    moved["qpos"] = moved["qpos"] + 1.0
    moved["tcp_pose"] = moved["tcp_pose"] + 0.5
    torch.manual_seed(0)
    blind = build_policy("vla_fusion", method_config("vla_fusion", state_token=False))
    assert "qpos" not in blind.required_keys
    torch.testing.assert_close(blind.logits(moved), blind.logits(obs))
    torch.manual_seed(0)
    with_state = build_policy("vla_fusion", method_config("vla_fusion"))
    assert {"qpos", "ft_wrench"} <= set(with_state.required_keys)
    assert not torch.allclose(with_state.logits(moved), with_state.logits(obs))


@pytest.mark.parametrize("method", [name for name, (_, cls) in METHODS.items() if cls.learns == "offline"])
def test_with_white_balance_every_learned_method_sees_past_a_coloured_light(method):
    from bvcf.train import TrainConfig, policy_fields

    misses = {}
    for white_balance in (False, True):
        torch.manual_seed(0)
        policy = build_policy(method, method_config(method, **policy_fields(TrainConfig(method=method,
                                                                                      white_balance=white_balance))))
        batch = fake_batch(b=2, t=policy.window or 3, size=IMAGE_SIZE.get(method, 32))
        batch["observation", "rgb"] = batch["observation", "rgb"] // 2 + 40  # a 20% cast neither clips nor rounds much
        cast = batch.clone()
        cast["observation", "rgb"] = (batch["observation", "rgb"].float() * torch.tensor([1.2, 1.0, 0.8])).round() \
            .to(torch.uint8)
        losses = []
        for seen in (batch, cast):
            torch.manual_seed(1)  # the same dropout and diffusion noise for both pictures
            with torch.no_grad():
                losses.append(float(policy.loss(seen)["loss"]))
        misses[white_balance] = abs(losses[0] - losses[1]) / abs(losses[0])
    assert misses[True] < 5e-5 and misses[False] > 3 * misses[True], misses


@pytest.mark.parametrize("method", ["bvcf", *LEARNED])
def test_every_learned_method_learns_the_scaffolds_yaw_label_where_the_task_gives_one(method):
    """The scaffold's ``target_yaw_error`` supervises a yaw head of each method alike (its term falls as the head
    trains); without the label's period there is no head and no term."""
    import math

    torch.manual_seed(0)
    small = dict(encoder="small") if method == "diffusion_policy" else {}  # the head's wiring, fast
    policy = build_policy(method, method_config(method, yaw_period=math.pi / 2, **small))
    batch = fake_batch(b=4, t=policy.window or 3, size=32)
    batch["target_yaw_error"] = torch.tensor([-0.6, -0.2, 0.3, 0.7]).unsqueeze(1).expand(batch.batch_size).clone()
    for sample in range(4):  # pictures that tell the samples apart, as a turned hole does
        batch["observation", "rgb"][sample] = 30 + 60 * sample
    before = float(policy.loss(batch)["loss_yaw"])
    optimizer = torch.optim.Adam(policy.yaw_head.parameters(), lr=1e-2)
    for _ in range(100):
        loss = policy.loss(batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert float(policy.loss(batch)["loss_yaw"]) < 0.5 * before
    bare = build_policy(method, method_config(method, **small))
    assert bare.yaw_head is None and "loss_yaw" not in bare.loss(batch).keys()
