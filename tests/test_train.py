"""bvcf.train: the loss falls, resume is exact, bad checkpoints and NaNs stop with a message, DDP runs."""

import dataclasses
import math
import os
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from bvcf.checkpoint import CheckpointError
from bvcf.data.demonstrations import CollectConfig, collect
from bvcf.data.dataset import DemonstrationError, load_demonstrations, window_buffer
from bvcf.model.policy import BVCFPolicy
from bvcf.registry import build_policy, method_config
from bvcf.train import TrainConfig, check_config, policy_fields, train


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("grasp-demos")
    return collect(CollectConfig(task="UR5eGrasp-v1", episodes=2, obs_mode="rgbd", camera_size=32, out=out)).trajectory_path


def tiny(demos, run_dir, **changes):
    base = TrainConfig(demo_path=demos, dagger_rounds=0, camera_size=32, epochs=2, batch_size=2, window=4, run_dir=run_dir,
                       checkpoint_every=3, eval_episodes=0)
    return dataclasses.replace(base, **changes)


def fixed_batch_loss(policy, demos):
    torch.manual_seed(123)
    batch = window_buffer(load_demonstrations(demos), 4, 4).sample().reshape(4, 4)
    with torch.no_grad():
        return float(policy.loss(batch)["loss"])


@pytest.mark.parametrize("padding", [(0, 0), (1, 7)])
def test_a_buffer_over_several_parts_stores_and_samples_what_their_concatenation_gives(demos, padding):
    """DAgger's aggregate is stored part by part, never concatenated: the storage and the windows it samples
    are those of the padded concatenation."""
    from bvcf.data.dataset import pad_episodes

    first = load_demonstrations(demos)
    second = first.clone()
    second["episode"] += int(first["episode"].max()) + 1
    batches = []
    for parts in ([first, second], pad_episodes(torch.cat([first, second]), *padding)):
        buffer = window_buffer(parts, 4, 4, padding if isinstance(parts, list) else (0, 0))
        torch.manual_seed(5)
        batches.append((buffer.storage[:], buffer.sample()))
    (stored_parts, sampled_parts), (stored_whole, sampled_whole) = batches
    assert len(stored_parts) == len(stored_whole)
    assert (stored_parts == stored_whole).all()
    assert (sampled_parts == sampled_whole).all()
    without = second.exclude(("observation", "rgb"))
    with pytest.raises(ValueError, match="rgb"):
        window_buffer([first, without], 4, 4)


def test_a_tiny_run_lowers_the_loss(demos, tmp_path):
    config = tiny(demos, tmp_path, epochs=30, lr=1e-3)
    torch.manual_seed(config.seed)
    initial = build_policy("bvcf", method_config("bvcf", **policy_fields(config)))
    trained = train(config)["policy"]
    before, after = fixed_batch_loss(initial, demos), fixed_batch_loss(trained, demos)
    assert after < 0.7 * before, (before, after)


def test_resume_after_a_stop_reproduces_the_uninterrupted_run(demos, tmp_path):
    whole = train(tiny(demos, tmp_path / "whole"))
    first = train(tiny(demos, tmp_path / "split", stop_after_steps=4))
    stopped = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)
    assert stopped["collect_wall_s"] == pytest.approx(first["collect_wall_s"], abs=0.1)
    stopped["collect_wall_s"] = 1000.0  # as if the first invocation had collected its demonstrations
    torch.save(stopped, tmp_path / "split" / "checkpoint.pt")
    resumed = train(tiny(demos, tmp_path / "split", resume=True))
    assert resumed["steps"] == whole["steps"]
    assert not first["finished"] and resumed["finished"]
    # the training and collecting time of a resumed run count every invocation (results.json reports them per cell)
    assert resumed["train_wall_s"] >= first["train_wall_s"] > 0
    assert resumed["collect_wall_s"] >= 1000.0
    for (name, a), b in zip(whole["policy"].state_dict().items(), resumed["policy"].state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    saved = [torch.load(tmp_path / run / "checkpoint.pt", weights_only=True)["optimizer"] for run in ("whole", "split")]
    for a, b in zip(saved[0]["state"].values(), saved[1]["state"].values()):
        torch.testing.assert_close(a["exp_avg"], b["exp_avg"], rtol=0, atol=0)


def test_a_checkpoint_of_another_config_is_refused(demos, tmp_path):
    train(tiny(demos, tmp_path, stop_after_steps=3))
    with pytest.raises(CheckpointError, match="fusion"):
        train(tiny(demos, tmp_path, no_uaaf=True, resume=True))
    with pytest.raises(CheckpointError, match="lighting_augmentation"):
        train(tiny(demos, tmp_path, augment_color=0.25, resume=True))


def test_a_checkpoint_from_before_a_policy_option_resumes_only_at_the_value_it_was_trained_with(demos, tmp_path):
    """An option added to the policy config since a checkpoint was written (``added_fields``) counts at its
    recorded value: the run goes on where today's value is that one, and is refused where it is not."""
    from bvcf.checkpoint import atomic_save, load_checkpoint
    from bvcf.model.policy import BVCFConfig

    train(tiny(demos, tmp_path, stop_after_steps=3))
    path = tmp_path / "checkpoint.pt"
    old = load_checkpoint(path)
    added = BVCFConfig.added_fields
    old["identity"]["policy"] = {k: v for k, v in old["identity"]["policy"].items()
                                 if k not in ("keypoint_cell", "joint_dropout")}
    atomic_save(old, path)
    assert added["keypoint_cell"] == BVCFConfig.keypoint_cell and added["joint_dropout"] != BVCFConfig.joint_dropout
    with pytest.raises(CheckpointError, match="joint_dropout"):
        train(tiny(demos, tmp_path, resume=True))
    result = train(tiny(demos, tmp_path, resume=True, joint_dropout=added["joint_dropout"]))
    assert result["finished"] and result["steps"] > 3


def test_missing_or_corrupt_demonstrations_name_the_file_and_the_command(tmp_path):
    missing = tmp_path / "nothing.h5"
    with pytest.raises(DemonstrationError, match=r"nothing\.h5.*python -m bvcf\.collect"):
        load_demonstrations(missing, "UR5eGrasp-v1")
    broken = tmp_path / "broken.h5"
    broken.write_bytes(b"not hdf5")
    broken.with_suffix(".json").write_text('{"episodes": [{"episode_id": 0}]}')
    with pytest.raises(DemonstrationError, match=r"broken\.h5.*python -m bvcf\.collect"):
        load_demonstrations(broken, "UR5eGrasp-v1")


def test_a_nan_loss_stops_naming_the_step_and_term(demos, tmp_path, monkeypatch):
    calls = {"n": 0}
    original = BVCFPolicy.loss

    def poisoned(self, batch):
        terms = original(self, batch)
        calls["n"] += 1
        if calls["n"] == 5:
            terms["loss_recon"] = terms["loss_recon"] * float("nan")
            terms["loss"] = terms["loss"] + terms["loss_recon"]
        return terms

    monkeypatch.setattr(BVCFPolicy, "loss", poisoned)
    with pytest.raises(FloatingPointError, match=r"loss.* at step 4.*step 3"):
        train(tiny(demos, tmp_path))
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["step"] == 3


def test_ddp_with_torchrun_on_two_processes(demos, tmp_path):
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "bvcf.train",
               "--demo-path", str(demos), "--dagger-rounds", "0", "--camera-size", "32", "--epochs", "1", "--batch-size", "2", "--window", "4",
               "--eval-episodes", "0", "--run-dir", str(tmp_path)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "result.json").exists()


def test_the_final_evaluation_records_each_episode_and_the_checkpoint_reloads(demos, tmp_path):
    from bvcf.data.recording import find_recordings, load_recording
    from bvcf.checkpoint import load_policy

    result = train(tiny(demos, tmp_path, epochs=1, eval_episodes=1))
    assert result["episodes"] == 1
    (path,) = find_recordings(tmp_path)
    recording = load_recording(path)
    assert recording.meta["method"] == "bvcf" and recording.meta["seed"] == TrainConfig.eval_seed_start
    assert {"w_v", "w_c", "sigma_v", "sigma_c", "attention"} <= set(recording.diagnostics)
    assert recording.meta["success"] == bool(result["successes"])
    policy, identity = load_policy(tmp_path / "checkpoint.pt")
    assert identity["task"] == "UR5eGrasp-v1"
    for (name, a), b in zip(result["policy"].state_dict().items(), policy.state_dict().values()):
        torch.testing.assert_close(a, b, msg=name)


@pytest.mark.parametrize("method", ["dvs", "static_attention", "diffusion_policy", "vla_fusion"])
def test_baselines_train_and_checkpoint_through_the_same_loop(demos, tmp_path, method):
    from bvcf.checkpoint import load_policy

    # the demonstrations' 32 px pictures are too small for Diffusion Policy's ResNet-18 (it says so)
    options = dict(image_encoder="small") if method == "diffusion_policy" else {}
    result = train(tiny(demos, tmp_path, method=method, epochs=1, **options))
    policy, identity = load_policy(tmp_path / "checkpoint.pt")
    assert identity["method"] == method and result["steps"] > 0
    assert type(policy) is type(result["policy"])
    # an epoch passes every step once as a supervised one: all of a window's, one of a chunk's
    supervised = 1 if method in ("diffusion_policy", "vla_fusion") else 4  # the chunk methods, the window's steps
    assert result["steps"] == result["demo_steps"] // (2 * supervised)


def test_a_method_that_needs_keys_the_demonstrations_lack_is_refused(demos, tmp_path, monkeypatch):
    import bvcf.baselines.dvs as dvs

    monkeypatch.setattr(dvs, "policy_inputs", lambda goal: ("rgb", "tactile_image"))
    with pytest.raises(ValueError, match="tactile_image"):
        train(tiny(demos, tmp_path, method="dvs"))


def test_rl_ppo_trains_in_the_simulator_checkpoints_resumes_and_acts_without_images(tmp_path):
    from bvcf.envs import ManiSkillTorchRLEnv
    from bvcf.checkpoint import load_policy

    config = TrainConfig(method="rl_ppo", rl_frames=400, rl_frames_per_batch=200, rl_num_envs=2, run_dir=tmp_path,
                         eval_episodes=0)
    first = train(dataclasses.replace(config, stop_after_steps=200))
    assert first["steps"] == 200
    resumed = train(dataclasses.replace(config, resume=True))
    assert resumed["steps"] == 400
    assert not first["finished"] and resumed["finished"]  # bvcf.reproduce skips a finished run
    assert resumed["train_wall_s"] >= first["train_wall_s"] > 0
    assert list((tmp_path / "tb").iterdir())  # the training curve
    policy, identity = load_policy(tmp_path / "checkpoint.pt")
    assert identity["method"] == "rl_ppo" and "rgb" not in policy.required_keys
    assert "target_pose" in policy.required_keys  # the state, as ManiSkill's PPO reads it
    norm = policy.state_vector.norm
    assert float(norm.count) == 400 and bool((norm.var > 0).all())  # the running statistics are in the checkpoint
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["return_scale"]["count"] > 0
    env = ManiSkillTorchRLEnv("UR5eGrasp-v1", camera_size=32)
    obs = env.reset()
    action = policy.act(obs)["action"]
    env.close()
    assert action.shape == (1, 7) and bool((action.abs() <= 1).all())


def test_ppo_trains_and_evaluates_in_its_narrowed_setting_and_logs_its_curve_against_frames(tmp_path, monkeypatch):
    import bvcf.train_ppo as training_ppo
    from bvcf.curves import success_points
    from bvcf.tasks import setting_options

    setting = setting_options("UR5eGrasp-v1", ("cube_small",), 0.0)
    made, evaluated = [], []
    real_env = training_ppo.rl_env

    def env(task, seed, stride, task_options=None):
        made.append(task_options)
        return real_env(task, seed, stride, task_options)

    def record(policy, task, episodes, seed_start, *args, task_options=None, **kwargs):
        evaluated.append((episodes, task_options))
        return dict(success_rate=len(evaluated) / 10, successes=0, episodes=episodes,
                    mean_steps_to_success=float("nan"))

    monkeypatch.setattr(training_ppo, "rl_env", env)
    monkeypatch.setattr(training_ppo, "evaluate_policy", record)
    train(TrainConfig(method="rl_ppo", rl_frames=60, rl_frames_per_batch=20, rl_num_envs=1, rl_eval_every=40,
                      eval_episodes=8, objects=("cube_small",), pose_scale=0.0, run_dir=tmp_path))
    assert made == [setting]
    assert evaluated == [(2, setting), (8, setting)]  # a quarter of the episodes at frame 40, all at the end
    assert success_points(tmp_path / "tb") == [(40, pytest.approx(0.1)), (60, pytest.approx(0.2))]


def test_ppo_on_two_envs_learns_a_reward_above_what_its_random_initial_policy_collects(tmp_path):
    """A tiny run in the narrowed grasp setting (the cube at the centre): the dense reward per step of the last
    two batches is well above that of the first two, which the untrained, random policy collected."""
    from bvcf.curves import scalar_points

    train(TrainConfig(method="rl_ppo", rl_frames=8000, rl_frames_per_batch=1000, rl_num_envs=2, eval_episodes=0,
                      objects=("cube_small",), pose_scale=0.0, run_dir=tmp_path))
    rewards = [reward for _, reward in scalar_points(tmp_path / "tb", "train/reward")]
    assert len(rewards) == 8
    first, last = sum(rewards[:2]) / 2, sum(rewards[-2:]) / 2
    assert last > 1.5 * first > 0, rewards


def test_an_option_of_another_method_is_refused_naming_who_uses_it():
    from bvcf.train import TrainConfig, check_config

    for changes, message in ((dict(method="dvs", beta=2.0), "--beta does not apply to --method dvs.*bvcf"),
                             (dict(method="diffusion_policy", no_gat_tf=True), "--no-gat-tf does not apply"),
                             (dict(method="bvcf", rl_frames=5), "--rl-frames does not apply.*rl_ppo"),
                             (dict(method="rl_ppo", epochs=3), "--epochs: rl_ppo learns in the simulator"),
                             (dict(method="rl_ppo", eval_every=2), "--eval-every: rl_ppo learns.*--rl-eval-every"),
                             (dict(method="bvcf", rl_eval_every=100), "--rl-eval-every does not apply.*rl_ppo"),
                             (dict(method="bvcf", state_token=False), "--state-token does not apply.*vla_fusion")):
        with pytest.raises(ValueError, match=message):
            check_config(TrainConfig(**changes))
    check_config(TrainConfig(method="static_attention", beta=2.0))  # its config has the field
    check_config(TrainConfig(method="rl_ppo", rl_frames=400))
    check_config(TrainConfig(method="vla_fusion", state_token=False))



def test_each_methods_command_line_lists_and_takes_only_its_own_options(capsys):
    import tyro

    from bvcf.train import chosen_method, method_command_line

    assert chosen_method(["--epochs", "3", "--method", "dvs"]) == "dvs"
    assert chosen_method(["--method=rl_ppo"]) == "rl_ppo" and chosen_method([]) == "bvcf"

    def help_text(method: str) -> str:
        with pytest.raises(SystemExit):
            tyro.cli(method_command_line(method), args=["--method", method, "--help"])
        return capsys.readouterr().out

    dvs, bvcf, ppo = help_text("dvs"), help_text("bvcf"), help_text("rl_ppo")
    assert "--epochs" in dvs and "--beta" not in dvs and "--no-uaaf" not in dvs and "--rl-frames" not in dvs
    assert "--beta" in bvcf and "--no-uaaf" in bvcf and "--rl-frames" not in bvcf
    assert "--rl-frames" in ppo and "--demos" not in ppo and "--dagger-rounds" not in ppo
    with pytest.raises(SystemExit):  # the parser refuses another method's option
        tyro.cli(method_command_line("dvs"), args=["--method", "dvs", "--beta", "2"])
    config = tyro.cli(method_command_line("dvs"), args=["--method", "dvs", "--epochs", "3"])
    assert config.method == "dvs" and config.epochs == 3 and config.beta == 1.0

def test_every_ablation_of_the_one_table_is_a_train_flag_a_label_and_a_table_2_row():
    import dataclasses

    from bvcf.registry import ABLATIONS, TABLE2_METHODS, ablation_flag, method_label, parse_label
    from bvcf.train import TrainConfig, policy_fields

    flags = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for switch in ABLATIONS:
        assert flags[switch].type in (bool, "bool") and flags[switch].default is False, switch
        label = method_label("bvcf", policy_fields(TrainConfig(**{switch: True})))
        assert label == f"bvcf-{switch}" and parse_label(label) == ("bvcf", (switch,))
        assert label in TABLE2_METHODS and ablation_flag(switch) == "--" + switch.replace("_", "-")


def test_the_training_cost_comes_from_the_checkpoint_or_for_an_older_one_from_its_curve(demos, tmp_path):
    from bvcf.checkpoint import atomic_save, training_cost

    result = train(tiny(demos, tmp_path, epochs=4))
    path = tmp_path / "checkpoint.pt"
    cost = training_cost(path)
    assert cost["train_wall_source"] == "checkpoint" and cost["steps"] == result["steps"]
    assert cost["train_wall_s"] == pytest.approx(result["train_wall_s"], abs=0.2)
    assert cost["collect_wall_s"] == 0.0  # the demonstrations were given, nothing was collected
    assert cost["dagger_rounds"] == result["dagger_rounds"] == 0  # what the report compares methods' rounds by
    older = torch.load(path, weights_only=True)
    del older["train_wall_s"]
    atomic_save(older, path)
    cost = training_cost(path)
    assert cost["train_wall_source"].startswith("training curve")
    assert 0 <= cost["train_wall_s"] <= result["train_wall_s"] + 0.2


def test_each_task_trains_by_default_with_the_budget_it_was_measured_with():
    from bvcf.train import TASK_BUDGETS, with_task_budget

    assert with_task_budget(TrainConfig(task="UR5ePegInsertion-v1")).demos == TASK_BUDGETS["UR5ePegInsertion-v1"]["demos"]
    assert with_task_budget(TrainConfig(task="UR5eDynamicOps-v1")).epochs == TASK_BUDGETS["UR5eDynamicOps-v1"]["epochs"]
    given = with_task_budget(TrainConfig(task="UR5ePegInsertion-v1", demos=7, epochs=3))
    assert (given.demos, given.epochs) == (7, 3)  # given on the command line: kept
    assert with_task_budget(TrainConfig()).dagger_rounds == TASK_BUDGETS["UR5eGrasp-v1"]["dagger_rounds"] >= 1
    assert with_task_budget(TrainConfig(method="rl_ppo")).dagger_rounds == 0  # PPO learns from rewards
    assert with_task_budget(TrainConfig(dagger_rounds=0)).dagger_rounds == 0
    with pytest.raises(ValueError, match="--demos must be >= 1"):
        check_config(TrainConfig(demos=0))
    with pytest.raises(ValueError, match=r"--augment-color must be in \[0, 1\)"):
        check_config(TrainConfig(demos=150, augment_color=1.5))
    for changes, message in ((dict(action_chunk=0), "--action-chunk must be >= 1, got 0"),
                             (dict(state_dropout=1.0), r"--state-dropout must be in \[0, 1\)"),
                             (dict(action_head="softmax"), "--action-head must be one of bins, l1, got 'softmax'"),
                             (dict(patch_encoder="resnet"), "--patch-encoder must be one of linear, conv, got 'resnet'"),
                             (dict(method="diffusion_policy", image_encoder="vit"), "--image-encoder must be one of"),
                             (dict(method="diffusion_policy", image_encoder_width=40), "multiple of 16, got 40")):
        with pytest.raises(ValueError, match=message):
            check_config(TrainConfig(**{"method": "vla_fusion", **changes}))
    with pytest.raises(ValueError, match=r"--rl-gamma must be in \(0, 1\], got 1.5"):
        check_config(TrainConfig(method="rl_ppo", rl_gamma=1.5))
    with pytest.raises(ValueError, match="rl-gae-lambda"):
        check_config(TrainConfig(method="dvs", rl_gae_lambda=0.5))  # an option of PPO alone


def test_no_method_on_any_task_evaluates_on_a_test_seed_while_training(demos, tmp_path, monkeypatch):
    """The end-of-training and --eval-every evaluations draw validation seeds (bvcf.seeds) for every method and
    task; a range that meets the test seeds is refused naming both, unless asked for explicitly."""
    import bvcf.train as training
    import bvcf.train_ppo as training_ppo
    from bvcf.registry import METHODS, is_trainable
    from bvcf.seeds import TEST_SEEDS, VALIDATION_SEEDS
    from bvcf.tasks import TASK_IDS

    for method in [m for m in METHODS if is_trainable(m)]:
        for task in TASK_IDS:
            config = TrainConfig(method=method, task=task)
            check_config(config)
            seeds = range(config.eval_seed_start, config.eval_seed_start + config.eval_episodes)
            assert seeds.start in VALIDATION_SEEDS and seeds.stop - 1 in VALIDATION_SEEDS, (method, task)
            with pytest.raises(ValueError, match=r"99950\.\.100049 overlap the test seeds 100000\.\.199999"):
                check_config(dataclasses.replace(config, eval_seed_start=99_950))
            check_config(dataclasses.replace(config, eval_seed_start=99_950, allow_test_seeds=True))
    used = []

    def record(policy, task, episodes, seed_start, *args, **kwargs):
        used.extend(range(seed_start, seed_start + episodes))
        return dict(success_rate=0.0, successes=0, episodes=episodes, mean_steps_to_success=float("nan"))

    monkeypatch.setattr(training, "evaluate_policy", record)
    monkeypatch.setattr(training_ppo, "evaluate_policy", record)
    train(tiny(demos, tmp_path / "bc", epochs=2, eval_every=1, eval_episodes=8))
    train(TrainConfig(method="rl_ppo", rl_frames=40, rl_frames_per_batch=20, eval_episodes=2,
                      run_dir=tmp_path / "ppo"))
    assert used and not set(used) & set(TEST_SEEDS)


def test_ppo_normalisers_match_their_closed_forms_and_the_training_envs_draw_disjoint_seeds():
    from bvcf.baselines.rl_ppo import RunningNorm
    from bvcf.train_ppo import ReturnScale

    g = torch.Generator().manual_seed(0)
    data = torch.randn(300, 5, generator=g) * torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]) + 7.0
    norm = RunningNorm(5)
    for chunk in data.split(70):
        norm.update(chunk)
    torch.testing.assert_close(norm.mean.float(), data.mean(0))
    torch.testing.assert_close(norm.var.float(), data.var(0, unbiased=False))
    assert float(norm(data).std(0).mean()) == pytest.approx(1.0, abs=0.01)
    assert torch.equal(RunningNorm(5, enabled=False)(data), data)

    reward = torch.ones(2, 6, 1)
    done = torch.zeros(2, 6, 1, dtype=torch.bool)
    done[:, 2] = True
    scale = ReturnScale(gamma=0.5)
    scaled = scale(reward, done)
    returns = torch.tensor([1.0, 1.5, 1.75, 1.0, 1.5, 1.75]).repeat(2).double()  # reset after each episode
    assert scale.var == pytest.approx(float(returns.var(unbiased=False)))
    torch.testing.assert_close(scaled, reward / (scale.var ** 0.5 + 1e-8))

    from bvcf.envs import ManiSkillTorchRLEnv

    envs = [ManiSkillTorchRLEnv("UR5eGrasp-v1", obs_mode="state", seed=100 + i, seed_stride=2) for i in range(2)]
    seeds = [[] for _ in envs]
    for env, drawn in zip(envs, seeds):
        for _ in range(3):
            drawn.append(env._next_seed)
            env.reset()
        env.close()
    assert seeds == [[100, 102, 104], [101, 103, 105]]


def test_the_run_hands_on_the_average_of_its_weights_under_a_cosine_rate(demos, tmp_path):
    from bvcf.checkpoint import load_policy
    from bvcf.train import lr_factor

    factors = [lr_factor("cosine", k, 1000) for k in range(1000)]
    assert factors[0] < 0.1 and max(factors) == pytest.approx(1.0) and factors[-1] < 1e-4
    assert all(b <= a for a, b in zip(factors[20:], factors[21:]))  # decays after the warm-up
    assert lr_factor("constant", 999, 1000) == 1.0
    result = train(tiny(demos, tmp_path / "average", epochs=6))
    saved = torch.load(tmp_path / "average" / "checkpoint.pt", weights_only=True)
    assert saved["n_averaged"] == result["steps"]
    differ = [k for k in saved["model"] if saved["model"][k].is_floating_point()
              and not torch.equal(saved["model"][k], saved["live_model"][k])]
    assert differ  # the average is not the last weights
    loaded, _ = load_policy(tmp_path / "average" / "checkpoint.pt")
    for name, value in loaded.policy.state_dict().items():
        torch.testing.assert_close(value, saved["model"][name], rtol=0, atol=0)
    train(tiny(demos, tmp_path / "last", weight_average=0.0))
    assert "live_model" not in torch.load(tmp_path / "last" / "checkpoint.pt", weights_only=True)
    with pytest.raises(ValueError, match="--lr-schedule"):
        check_config(tiny(demos, tmp_path, lr_schedule="step"))


def test_the_demonstrations_are_shared_between_levels_by_their_weights():
    from bvcf.train import demo_shares

    def shares(**options):
        config = TrainConfig(demos=150, **options)
        check_config(config)
        return [(level, episodes) for level, episodes, _ in demo_shares(config)]

    assert shares() == [("none", 50), ("moderate", 50), ("strong", 50)]
    assert shares(demo_weights=(4.0, 1.0, 1.0)) == [("none", 100), ("moderate", 25), ("strong", 25)]
    assert shares(demo_levels=("none", "strong"), demo_weights=(1.0, 2.0)) == [("none", 50), ("strong", 100)]
    for weights in ((1.0, 1.0), (1.0, 0.0, 1.0)):
        with pytest.raises(ValueError, match="--demo-weights"):
            check_config(TrainConfig(demos=150, demo_weights=weights))


def test_demonstrations_with_yaw_noise_are_a_collection_of_their_own():
    """The yaw noise makes other episodes, so they go to a folder (and a collection manifest) of their own, and
    the noise-free default keeps the folder it had."""
    from bvcf.train import demo_collections, demo_shares

    plain = [path for _, _, path in demo_shares(TrainConfig(task="UR5ePegInsertion-v1", demos=300))]
    turned = TrainConfig(task="UR5ePegInsertion-v1", demos=300, demo_yaw_noise=0.2)
    check_config(turned)
    assert [path.parent.name for path in plain][0] == "UR5ePegInsertion-v1-64-noise0.05-none"
    assert [path.parent.name for _, _, path in demo_shares(turned)][0] == "UR5ePegInsertion-v1-64-noise0.05-yawnoise0.2-none"
    assert {collection.yaw_noise for collection in demo_collections(turned)} == {0.2}
    with pytest.raises(ValueError, match="--demo-yaw-noise"):
        check_config(TrainConfig(demo_yaw_noise=1.5))


def test_demonstrations_of_a_revised_expert_are_not_mixed_with_the_older_ones(tmp_path):
    """Dynamic operations' expert changed its behaviour after a place: its demonstrations go to a folder of their
    own, their manifest records the revision, and a folder of the older expert is refused, not topped up."""
    import json

    from bvcf.data.demonstrations import MANIFEST, Collection, _settings
    from bvcf.train import demo_collections, demo_shares

    config = TrainConfig(task="UR5eDynamicOps-v1", demos=30)
    assert [path.parent.name for _, _, path in demo_shares(config)][0] == "UR5eDynamicOps-v1-64-noise0.05-expert2-none"
    collection = demo_collections(config)[0]
    assert _settings(collection)["expert_revision"] == 2
    assert "expert_revision" not in _settings(demo_collections(TrainConfig(demos=30))[0])
    older = {k: v for k, v in _settings(collection).items() if k != "expert_revision"}
    folder = tmp_path / "older"
    folder.mkdir()
    (folder / MANIFEST).write_text(json.dumps(dict(settings=older, attempts={})))
    with pytest.raises(FileExistsError, match="different collection"):
        Collection(dataclasses.replace(collection, out=folder)).prepare()


def test_the_lighting_augmentation_casts_a_colour_and_a_shading_ramp_shared_over_a_window():
    from bvcf.data.dataset import augment

    b, t, size = 8, 3, 16
    grey = torch.full((b, t, size, size, 3), 120, dtype=torch.uint8)
    depth = torch.full((b, t, size, size, 1), 400, dtype=torch.int16)
    intrinsic = torch.eye(3).expand(b, t, 3, 3).clone()
    obs = TensorDict(dict(rgb=grey, depth=depth, intrinsic=intrinsic), batch_size=[b, t])
    plain = augment(obs, 0, torch.Generator().manual_seed(0))["rgb"].float()
    # the brightness alone: every pixel and channel of a frame alike
    assert (plain == plain[:, :, :1, :1, :1]).all()
    coloured = augment(obs, 0, torch.Generator().manual_seed(0), color=0.5)["rgb"].float()
    assert (coloured == coloured[:, :, :1, :1]).all()  # uniform over the image
    assert (coloured.amax(-1) - coloured.amin(-1)).amax() > 20  # the channels parted
    shaded = augment(obs, 0, torch.Generator().manual_seed(0), shading=0.5)["rgb"].float()
    assert (shaded == shaded[..., :1]).all()  # a grey light
    assert (shaded == shaded[:, :1]).all()  # one ramp per window, shared over its steps
    corners = shaded[:, 0, [0, 0, -1, -1], [0, -1, 0, -1], 0]
    assert (corners.amax(1) - corners.amin(1)).amax() > 20  # brighter on one side than the other
    centre = shaded[:, 0, size // 2 - 1:size // 2 + 1, size // 2 - 1:size // 2 + 1, 0].mean((1, 2))
    assert torch.allclose(centre, plain[:, 0, 0, 0, 0], atol=8)  # a ramp about the picture's middle
    assert torch.equal(augment(obs, 0, torch.Generator().manual_seed(0), shading=0.5)["depth"], depth)
    with pytest.raises(ValueError, match="shading"):
        augment(obs, 0, shading=1.0)


def test_the_shift_augmentation_moves_the_image_and_its_principal_point_together_and_pads_with_the_edge():
    from bvcf.data.dataset import augment

    b, t, size = 6, 3, 16
    rgb = torch.zeros(b, t, size, size, 3, dtype=torch.uint8)
    rgb[:, :, 7, 9] = 200  # one bright pixel at row 7, column 9 of every frame
    depth = torch.zeros(b, t, size, size, 1, dtype=torch.int16)
    depth[:, :, :, 0] = 500  # the left edge: what replicate padding repeats on a shift to the right
    intrinsic = torch.eye(3).expand(b, t, 3, 3).clone()
    intrinsic[..., 0, 2], intrinsic[..., 1, 2] = 8.0, 8.0
    obs = TensorDict(dict(rgb=rgb, depth=depth, intrinsic=intrinsic), batch_size=[b, t])
    out = augment(obs, 3, torch.Generator().manual_seed(0))
    assert out["rgb"].dtype == torch.uint8 and out["depth"].dtype == torch.int16
    assert out["rgb"].shape == rgb.shape and out["depth"].shape == depth.shape
    moved = 0
    for i in range(b):
        bright = (out["rgb"][i, :, :, :, 0] > 100).nonzero()[:, 1:]  # (row, column) in each of the t frames
        assert len(bright) == t and (bright == bright[0]).all()  # one shift per window, shared over its steps
        row, column = bright[0].tolist()
        # the pixel and the principal point move together, so the pixel keeps its ray
        assert torch.allclose(out["intrinsic"][i, :, 0, 2], torch.tensor(8.0 + column - 9))
        assert torch.allclose(out["intrinsic"][i, :, 1, 2], torch.tensor(8.0 + row - 7))
        if column > 9:  # shifted right: the new left columns repeat the edge
            assert (out["depth"][i, :, :, :column - 9, 0] == 500).all()
        moved += (row, column) != (7, 9)
    assert moved > 0


def test_the_sensor_noise_augmentation_adds_strongs_noise_at_a_random_level_per_window(tmp_path):
    """``--augment-sensor-noise S``: each window's depth and wrench get up to S times ``strong``'s noise, one level
    per window (some windows almost clean, some at ``strong``); the colour picture and every other draw stay as
    they were; a value out of range is refused."""
    from bvcf.data.dataset import augment
    from bvcf.tasks.disturbances import PRESETS

    b, t, size = 200, 2, 16
    obs = TensorDict(dict(rgb=torch.full((b, t, size, size, 3), 90, dtype=torch.uint8),
                          depth=torch.full((b, t, size, size, 1), 300, dtype=torch.int16),
                          intrinsic=torch.eye(3).expand(b, t, 3, 3).clone(),
                          ft_wrench=torch.zeros(b, t, 6)), batch_size=[b, t])
    plain = augment(obs, 2, torch.Generator().manual_seed(0))
    out = augment(obs, 2, torch.Generator().manual_seed(0), sensor_noise=1.0)
    for key in ("rgb", "intrinsic"):
        assert torch.equal(out[key], plain[key])
    assert torch.equal(plain["depth"], obs["depth"]) and torch.equal(plain["ft_wrench"], obs["ft_wrench"])
    strong = PRESETS["strong"]
    dropped = (out["depth"] == 0).flatten(1).float().mean(1)
    assert 0.3 * strong.depth_dropout_prob < float(dropped.mean()) < 0.7 * strong.depth_dropout_prob  # U[0, 1] x 5%
    assert float(dropped.max()) < 2 * strong.depth_dropout_prob and float(dropped.min()) < 0.01
    force = out["ft_wrench"][..., :3].flatten(1).std(1)
    assert float(force.max()) < 1.5 * strong.ft_force_noise_std and float(force.min()) < 0.2 * strong.ft_force_noise_std
    with pytest.raises(ValueError, match="augment-sensor-noise"):
        check_config(TrainConfig(augment_sensor_noise=-1.0, run_dir=tmp_path))


def test_the_calibration_augmentation_reports_a_turned_and_moved_camera_and_keeps_the_picture():
    """What a miscalibrated camera reports: back-projected points moved rigidly (distances kept), their
    differences turned by up to the angle, one error per window; without it the extrinsics and every other
    draw stay as they were."""
    from bvcf.data.dataset import augment, check_calibration
    from bvcf.model.perception import camera_to_world

    b, t, size = 64, 3, 8
    generator = torch.Generator().manual_seed(1)
    rotation = torch.linalg.qr(torch.randn(3, 3, generator=generator))[0]
    rotation = rotation * torch.det(rotation)  # proper
    extrinsic = torch.cat([rotation, torch.tensor([[0.1], [-0.2], [0.5]])], 1).expand(b, t, 3, 4).clone()
    obs = TensorDict(dict(rgb=torch.full((b, t, size, size, 3), 90, dtype=torch.uint8),
                          depth=torch.full((b, t, size, size, 1), 300, dtype=torch.int16),
                          intrinsic=torch.eye(3).expand(b, t, 3, 3).clone(), extrinsic=extrinsic), batch_size=[b, t])
    plain = augment(obs, 2, torch.Generator().manual_seed(0))
    assert torch.equal(plain["extrinsic"], extrinsic)
    out = augment(obs, 2, torch.Generator().manual_seed(0), calibration=(3.0, 8.0))
    for key in ("rgb", "depth", "intrinsic"):  # the picture and its draws as without the option
        assert torch.equal(out[key], plain[key])
    assert torch.equal(out["extrinsic"], out["extrinsic"][:, :1].expand_as(out["extrinsic"]))  # one per window
    points = torch.tensor([[0.0, 0.0, 0.3], [0.05, 0.0, 0.3]]).expand(b, 2, 3)  # camera frame, 5 cm apart
    seen = camera_to_world(points, out["extrinsic"][:, 0])
    truth = camera_to_world(points, extrinsic[:, 0])
    assert torch.allclose((seen[:, 1] - seen[:, 0]).norm(dim=-1), torch.tensor(0.05), atol=1e-6)
    turned = torch.rad2deg(torch.arccos(torch.nn.functional.cosine_similarity(
        seen[:, 1] - seen[:, 0], truth[:, 1] - truth[:, 0], dim=-1).clamp(max=1.0)))
    assert turned.max() <= 3.0 + 1e-3 and turned.max() > 1.0
    moved = (seen[:, 0] - truth[:, 0]).norm(dim=-1)
    assert moved.max() <= 0.008 + 0.3 * math.radians(3.0) + 1e-5 and moved.max() > 0.004
    for bad in ((46.0, 1.0), (1.0, -1.0), (float("nan"), 0.0), (1.0,)):
        with pytest.raises(ValueError, match="DEGREES MM"):
            check_calibration("--x", bad)


def wrist_pictures_of_turned_cameras(turns: list[tuple[tuple[float, float, float], float]]):
    """UR5ePegInsertion-v1's wrist picture at seed 0 as (rgb, depth, intrinsic), and for each (axis, degrees) of
    ``turns`` the (rgb, depth) SAPIEN renders with the wrist camera turned on its mount by that angle about that
    axis of SAPIEN's camera frame (x forward, the line of sight; y left; z up)."""
    import gymnasium as gym
    import sapien

    import bvcf.tasks  # noqa: F401  (registers the tasks)
    from bvcf.tasks.disturbances.scene import rotation_about

    env = gym.make("UR5ePegInsertion-v1", obs_mode="rgbd", camera_width=64, camera_height=64)
    obs, _ = env.reset(seed=0)

    def wrist(o):
        return (o["sensor_data"]["wrist_camera"]["rgb"].clone(), o["sensor_data"]["wrist_camera"]["depth"].clone(),
                o["sensor_param"]["wrist_camera"]["intrinsic_cv"].clone())

    unturned = wrist(obs)
    camera = env.unwrapped.scene.sensors["wrist_camera"].camera._render_cameras[0]
    nominal = torch.as_tensor(camera.get_local_pose().to_transformation_matrix(), dtype=torch.float64)
    seen = []
    for axis, degrees in turns:
        turn = torch.eye(4, dtype=torch.float64)
        turn[:3, :3] = rotation_about(torch.tensor(axis, dtype=torch.float64), math.radians(degrees))
        camera.set_local_pose(sapien.Pose((nominal @ turn).numpy()))
        env.unwrapped.scene.sensors["wrist_camera"].camera._cached_local_pose = None
        seen.append(wrist(env.unwrapped.get_obs())[:2])
    env.close()
    return unturned, seen


def test_the_roll_augmentation_shows_the_picture_of_a_camera_turned_about_its_line_of_sight(tmp_path):
    """``--augment-roll``: the wrist picture rolled by an angle is the one the simulator renders with the camera
    turned by that angle about its optical axis (much nearer it than the picture unturned or turned the other
    way); one turn per window within the range; every other draw as without it; a range out of bounds refused."""
    from bvcf.data.dataset import augment, rolled

    turns = [((1.0, 0.0, 0.0), degrees) for degrees in (4.0, -4.0)]  # about the line of sight
    (rgb, depth, intrinsic), seen = wrist_pictures_of_turned_cameras(turns)
    for (_, degrees), (seen_rgb, seen_depth) in zip(turns, seen):
        misses = {}
        for name, angle in (("same", degrees), ("none", 0.0), ("opposite", -degrees)):
            turned_rgb, turned_depth = rolled(rgb, depth, intrinsic, torch.tensor([angle]))
            misses[name] = ((turned_depth - seen_depth).abs() > 5).float().mean()
        assert misses["same"] < 0.6 * misses["none"] and misses["none"] < 0.7 * misses["opposite"], misses

    b, t, size = 64, 2, 16
    image = torch.zeros(b, t, size, size, 3, dtype=torch.uint8)
    image[:, :, 1, 8] = 200  # a bright pixel 7 pixels above the principal point, (8, 8)
    intrinsic = torch.eye(3).expand(b, t, 3, 3).clone()
    intrinsic[..., 0, 2], intrinsic[..., 1, 2] = 8.0, 8.0
    frames = TensorDict(dict(rgb=image, depth=torch.zeros(b, t, size, size, 1, dtype=torch.int16),
                             intrinsic=intrinsic), batch_size=[b, t])
    plain = augment(frames, 0, torch.Generator().manual_seed(0))
    out = augment(frames, 0, torch.Generator().manual_seed(0), roll=20.0)
    assert torch.equal(out["intrinsic"], plain["intrinsic"])
    columns = set()
    for i in range(b):
        frames_i = out["rgb"][i, :, :, :, 0]
        assert (frames_i == frames_i[0]).all()  # one turn per window
        rows, cols = (frames_i[0] > 100).nonzero().float().T  # nearest-neighbour may show the pixel twice
        assert len(cols) >= 1 and abs(cols.mean() + 0.5 - 8.0) <= 7.5 * math.sin(math.radians(20.0)) + 1
        columns.add(round(float(cols.mean()), 1))
    assert len(columns) > 3
    with pytest.raises(ValueError, match="augment-roll"):
        check_config(TrainConfig(augment_roll=50.0, run_dir=tmp_path))


def test_the_turn_augmentation_shows_the_picture_of_a_camera_tilted_on_its_mount(tmp_path):
    """``--augment-turn``: the wrist picture turned by a rotation is the one the simulator renders with the camera
    turned on its mount by it, about either horizontal axis of the camera (much nearer it, in colour and depth,
    than the picture unturned or turned the other way); with no turn every draw is as without the option; a range
    out of bounds refused."""
    from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_matrix

    from bvcf.data.dataset import augment, turned

    # tilts about the picture's horizontal and vertical axes
    turns = [(axis, degrees) for axis in ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)) for degrees in (4.0, -4.0)]
    (rgb, depth, intrinsic), seen = wrist_pictures_of_turned_cameras(turns)
    # SAPIEN's camera frame (x forward, y left, z up) in OpenCV's (x right, y down, z forward)
    sapien_to_cv = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    for (axis, degrees), (seen_rgb, seen_depth) in zip(turns, seen):
        misses = {}
        for name, angle in (("same", degrees), ("none", 0.0), ("opposite", -degrees)):
            cv_axis = sapien_to_cv @ torch.tensor(axis, dtype=torch.float64) * math.radians(angle)
            turned_rgb, turned_depth = turned(rgb, depth, intrinsic, axis_angle_to_matrix(cv_axis[None]))
            misses[name] = float(((turned_depth - seen_depth).abs() > 5).float().mean()
                                 + ((turned_rgb.float() - seen_rgb.float()).abs().amax(-1) > 30).float().mean())
        assert misses["same"] < 0.5 * misses["none"] and misses["none"] < misses["opposite"], (axis, misses)

    frames = TensorDict(dict(rgb=rgb[:, None].expand(4, 2, -1, -1, -1).clone(),
                             depth=depth[:, None].expand(4, 2, -1, -1, -1).clone(),
                             intrinsic=intrinsic[:, None].expand(4, 2, -1, -1).clone()), batch_size=[4, 2])
    plain = augment(frames, 2, torch.Generator().manual_seed(0))
    out = augment(frames, 2, torch.Generator().manual_seed(0), turn=3.0)
    assert torch.equal(out["intrinsic"], plain["intrinsic"]) and not torch.equal(out["rgb"], plain["rgb"])
    assert (out["rgb"][:, 0] == out["rgb"][:, 1]).all()  # one turn per window
    with pytest.raises(ValueError, match="augment-turn"):
        check_config(TrainConfig(augment_turn=50.0, run_dir=tmp_path))


def test_a_variant_changes_a_closed_loop_field_of_a_trained_checkpoint_and_nothing_else(demos, tmp_path):
    """``python -m bvcf.variant``: the variant loads with the field changed and the same weights, records what it
    came from; a field that shapes the model, a bad value, no field and overwriting the source are refused."""
    from bvcf.checkpoint import load_policy
    from bvcf.variant import VariantConfig, main

    train(tiny(demos, tmp_path / "run", stop_after_steps=3))
    source, out = tmp_path / "run" / "checkpoint.pt", tmp_path / "level" / "checkpoint.pt"
    identity = main(VariantConfig(source=source, out=out, set=("level_camera=true", "aligned_descent=0.005")))
    assert identity["variant_of"] == dict(source=str(source), changed=dict(level_camera=True, aligned_descent=0.005))
    original, _ = load_policy(source)
    variant, loaded = load_policy(out)
    assert variant.config.level_camera and variant.config.aligned_descent == 0.005
    assert not original.config.level_camera and loaded["task"] == "UR5eGrasp-v1"
    for (name, a), b in zip(original.state_dict().items(), variant.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    again = main(VariantConfig(source=out, out=tmp_path / "again.pt", set=("aligned_descent=0",)))
    assert again["variant_of"] == dict(source=str(source), changed=dict(level_camera=True, aligned_descent=0))
    for bad, message in ((("fusion=\"learned\"",), "FIELD one of aligned_descent, contact_guard, jam_wiggle, level_camera"),
                         (("aligned_descent=-1",), "aligned_descent must be >= 0"),
                         (("level_camera=yes",), "must be JSON"), ((), "names no field")):
        with pytest.raises(ValueError, match=message):
            main(VariantConfig(source=source, out=tmp_path / "bad.pt", set=bad))
    with pytest.raises(ValueError, match="overwrite its source"):
        main(VariantConfig(source=source, out=source, set=("level_camera=true",)))
    assert not (tmp_path / "bad.pt").exists()
