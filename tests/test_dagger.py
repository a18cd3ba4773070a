"""Labels: DART-style collection trains on the expert's clean command; DAgger labels the policy's own states,
resumes a killed round without losing or doubling an episode, and refuses what it cannot label."""

from __future__ import annotations

import dataclasses
import json

import h5py
import pytest
import torch
from tensordict import TensorDict

from bvcf.data.demonstrations import CollectConfig, collect
from bvcf.data.dagger import DAGGER_SEED_BASE, dagger_seed, round_file
from bvcf.data.dataset import LABEL_DATASET, load_demonstrations
from bvcf.policy_interface import Policy
from bvcf.train import TrainConfig, check_config, train


@pytest.fixture(scope="module")
def noisy_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("noisy")
    return collect(CollectConfig(task="UR5eGrasp-v1", episodes=2, obs_mode="rgbd", camera_size=32, out=out,
                                 action_noise=0.1)).trajectory_path


def test_noisy_collection_stores_the_clean_label_and_training_uses_it(noisy_demos):
    with h5py.File(noisy_demos, "r") as f:
        executed, clean = f["traj_0"]["actions"][()], f["traj_0"][LABEL_DATASET][()]
    assert executed.shape == clean.shape
    open_gripper = clean[:, 6] > 0
    difference = executed[:, :3] - clean[:, :3]
    assert abs(difference[open_gripper]).max() > 0.05  # the perturbation was executed ...
    assert abs(difference[~open_gripper]).max() == 0.0  # ... only while approaching
    steps = load_demonstrations(noisy_demos, "UR5eGrasp-v1")
    first = steps[steps["episode"] == 0]
    torch.testing.assert_close(first["action"], torch.from_numpy(clean))  # the label is the clean command
    torch.testing.assert_close(first["executed_action"], torch.from_numpy(executed))


def test_training_reads_as_many_demonstrations_as_asked_from_a_longer_file(noisy_demos):
    every = load_demonstrations(noisy_demos, "UR5eGrasp-v1")
    first = load_demonstrations(noisy_demos, "UR5eGrasp-v1", first=1)
    assert every["episode"].unique().tolist() == [0, 1]
    assert first["episode"].unique().tolist() == [0]
    torch.testing.assert_close(first["action"], every[every["episode"] == 0]["action"])


def test_dagger_refuses_what_it_cannot_label():
    with pytest.raises(ValueError, match="learns in the simulator"):
        check_config(TrainConfig(method="rl_ppo", dagger_rounds=1))
    with pytest.raises(ValueError, match="needs a privileged expert.*UR5eTable-v1 has none"):
        check_config(TrainConfig(task="UR5eTable-v1", dagger_rounds=1))
    assert DAGGER_SEED_BASE > 100_000 + 10_000 and dagger_seed(9, 9_999) < 1_000_000


def _seeds(path):
    episodes = json.loads(path.with_suffix(".json").read_text())["episodes"]
    return [ep["reset_kwargs"]["seed"] for ep in episodes]


def test_dagger_labels_the_policys_states_and_a_killed_round_resumes_without_doubling(noisy_demos, tmp_path,
                                                                                     monkeypatch):
    config = TrainConfig(demo_path=noisy_demos, camera_size=32, epochs=1, batch_size=2, window=4, run_dir=tmp_path,
                         eval_episodes=0, dagger_rounds=2, dagger_episodes=2, dagger_epochs=1)
    from mani_skill.utils.wrappers.record import RecordEpisode

    flushes = {"n": 0}
    real_flush = RecordEpisode.flush_trajectory

    def dies_in_round_two(self, *args, **kwargs):
        flushes["n"] += 1
        if flushes["n"] == 3:  # round 1's two episodes are done; killed after round 2's first
            real_flush(self, *args, **kwargs)
            raise KeyboardInterrupt
        return real_flush(self, *args, **kwargs)

    monkeypatch.setattr(RecordEpisode, "flush_trajectory", dies_in_round_two)
    with pytest.raises(KeyboardInterrupt):
        train(config)
    monkeypatch.setattr(RecordEpisode, "flush_trajectory", real_flush)
    first = round_file(tmp_path, 1)
    before = first.read_bytes()
    assert not (round_file(tmp_path, 2).parent / "round.json").exists()
    result = train(dataclasses.replace(config, resume=True))
    assert first.read_bytes() == before  # the finished round is kept as it was
    assert _seeds(first) == [dagger_seed(1, 0), dagger_seed(1, 1)]
    assert _seeds(round_file(tmp_path, 2)) == [dagger_seed(2, 0), dagger_seed(2, 1)]  # once each
    assert result["dagger_rounds"] == 2
    labelled = load_demonstrations(round_file(tmp_path, 2), "UR5eGrasp-v1")
    # the policy's commands were executed; the labels are the expert's, which differ from them
    assert not torch.allclose(labelled["action"], labelled["executed_action"])


def test_dagger_rounds_roll_out_at_the_level_asked_for_and_the_curve_has_the_point_before_them(
        noisy_demos, tmp_path, monkeypatch):
    import bvcf.train as training
    from bvcf.curves import scalar_points

    def evaluated(policy, task, episodes, seed_start, *args, **kwargs):
        return dict(success_rate=0.5, successes=episodes // 2, episodes=episodes, mean_steps_to_success=1.0)

    monkeypatch.setattr(training, "evaluate_policy", evaluated)
    config = TrainConfig(demo_path=noisy_demos, camera_size=32, epochs=1, batch_size=2, window=4, run_dir=tmp_path,
                         eval_episodes=4, eval_every=1, dagger_rounds=1, dagger_episodes=1, dagger_epochs=1,
                         dagger_level="strong")
    result = train(config)
    meta = json.loads(round_file(tmp_path, 1).with_suffix(".json").read_text())
    assert meta["env_info"]["env_kwargs"]["disturbance"] == "strong"
    points = [step for step, _ in scalar_points(tmp_path / "tb", "eval/success_rate")]
    phase_zero_end = min(points)
    assert 0 < phase_zero_end < result["steps"]  # the weights the round starts from are measured
    assert points == [phase_zero_end, result["steps"]]  # and the run's end once, by its full evaluation
    with pytest.raises(ValueError, match="--dagger-level must be one of none"):
        check_config(dataclasses.replace(config, dagger_level="stormy"))


def test_dagger_rounds_start_from_a_finished_run_at_their_own_learning_rate(noisy_demos, tmp_path):
    from bvcf.checkpoint import CheckpointError
    from bvcf.curves import scalar_points

    base = TrainConfig(demo_path=noisy_demos, camera_size=32, epochs=1, batch_size=2, window=4, eval_episodes=0,
                       dagger_rounds=0, lr=1e-3, run_dir=tmp_path / "phase0")
    phase_zero = train(base)
    source = tmp_path / "phase0" / "checkpoint.pt"
    rounds = dataclasses.replace(base, run_dir=tmp_path / "dagger", dagger_rounds=1, dagger_episodes=1,
                                 dagger_epochs=1, dagger_lr=1e-5, dagger_from=source)
    result = train(rounds)
    assert result["dagger_rounds"] == 1 and result["steps"] > phase_zero["steps"]
    rates = dict(scalar_points(tmp_path / "dagger" / "tb", "train/lr"))
    assert max(rate for step, rate in rates.items() if step <= phase_zero["steps"]) == pytest.approx(1e-3)
    assert max(rate for step, rate in rates.items() if step > phase_zero["steps"]) == pytest.approx(1e-5)
    with pytest.raises(CheckpointError, match="not this command without DAgger"):
        train(dataclasses.replace(rounds, run_dir=tmp_path / "other", camera_size=48))
    with pytest.raises(ValueError, match="give --dagger-rounds"):
        check_config(dataclasses.replace(rounds, dagger_rounds=0))
    with pytest.raises(ValueError, match="--dagger-lr must be"):
        check_config(dataclasses.replace(rounds, dagger_lr=0.0))


def test_a_round_that_teaches_targets_alone_keeps_its_commands_out_of_the_action_loss(noisy_demos, tmp_path,
                                                                                      monkeypatch):
    """``--dagger-labels targets``: the demonstrations' steps stay labelled with their commands, the round's are
    marked unlabelled for the action loss; the option is refused without rounds, for a method whose loss cannot
    honour it, and with an unknown value. ``--dagger-augment-calibration`` miscalibrates the rounds' windows in
    place of ``--augment-calibration``, which miscalibrates phase 0's; both are refused for a method that never
    reads the extrinsics, the rounds' without rounds."""
    import bvcf.train as training
    from bvcf.checkpoint import load_policy
    from bvcf.model.policy import BVCFPolicy

    seen, calibrations = [], []
    real_loss, real_augment = BVCFPolicy.loss, training.augment

    def recording(self, batch):
        seen.append(batch["action_labelled"].clone() if "action_labelled" in batch.keys() else None)
        return real_loss(self, batch)

    def augmenting(observation, *args, calibration=(0.0, 0.0), **kwargs):
        calibrations.append(tuple(calibration))
        return real_augment(observation, *args, calibration=calibration, **kwargs)

    monkeypatch.setattr(BVCFPolicy, "loss", recording)
    monkeypatch.setattr(training, "augment", augmenting)
    config = TrainConfig(demo_path=noisy_demos, camera_size=32, epochs=1, batch_size=8, window=4, run_dir=tmp_path,
                         eval_episodes=0, dagger_rounds=1, dagger_episodes=1, dagger_epochs=2,
                         dagger_labels="targets", dagger_augment_calibration=(3.0, 8.0), augment_calibration=(2.0, 4.0))
    train(config)
    phase_zero = [labels for labels in seen if labels is None]
    rounds = torch.cat([labels.flatten() for labels in seen if labels is not None])
    assert phase_zero and len(phase_zero) < len(seen)
    assert rounds.any() and not rounds.all()  # the demonstrations' windows and the round's, side by side
    # phase 0 on windows miscalibrated by its own option; the round's phase by the round's
    assert calibrations == [(2.0, 4.0)] * len(phase_zero) + [(3.0, 8.0)] * (len(seen) - len(phase_zero))
    identity = load_policy(tmp_path / "checkpoint.pt")[1]
    assert identity["dagger"]["augment_calibration"] == [3.0, 8.0]
    assert identity["calibration_augmentation"] == [2.0, 4.0]
    assert training.phase_calibration(dataclasses.replace(config, dagger_augment_calibration=(0.0, 0.0)), 1) == \
        (2.0, 4.0)  # without the rounds' own, every phase gets the run's
    with pytest.raises(ValueError, match="--augment-calibration: dvs does not read the camera extrinsics"):
        check_config(dataclasses.replace(config, method="dvs", dagger_augment_calibration=(0.0, 0.0)))
    with pytest.raises(ValueError, match="--augment-calibration takes DEGREES MM"):
        check_config(dataclasses.replace(config, augment_calibration=(50.0, 8.0)))
    with pytest.raises(ValueError, match="--dagger-augment-calibration augments the DAgger phases"):
        check_config(dataclasses.replace(config, dagger_rounds=0, dagger_labels="commands"))
    with pytest.raises(ValueError, match="dvs does not read the camera extrinsics.*bvcf, static_attention"):
        check_config(dataclasses.replace(config, method="dvs"))
    with pytest.raises(ValueError, match="DEGREES MM"):
        check_config(dataclasses.replace(config, dagger_augment_calibration=(-1.0, 8.0)))
    with pytest.raises(ValueError, match="give --dagger-rounds"):
        check_config(dataclasses.replace(config, dagger_rounds=0))
    with pytest.raises(ValueError, match="vla_fusion's loss has no term.*bvcf"):
        check_config(dataclasses.replace(config, method="vla_fusion"))
    with pytest.raises(ValueError, match="--dagger-labels must be one of commands, targets"):
        check_config(dataclasses.replace(config, dagger_labels="actions"))


class _Still(Policy):
    """Keeps the arm still, the gripper open (``opens``: the peg falls out of the hand) or closed."""

    def __init__(self, opens: bool):
        super().__init__()
        self.gripper = 1.0 if opens else -1.0

    def reset(self, env_ids=None):
        pass

    def act(self, obs):
        action = torch.zeros(obs.batch_size[0], 7)
        action[:, 6] = self.gripper
        return TensorDict(action=action, batch_size=obs.batch_size)


def test_a_dagger_round_stops_labelling_where_the_peg_has_left_the_hand(tmp_path):
    """Past a dropped peg the labeller would chase it on the table with an empty gripper; the task says the
    episode cannot succeed any more, and the round records nothing after it. A peg kept in the hand is
    labelled to the time limit."""
    from bvcf.data.dagger import collect_round

    lengths = {}
    for opens in (True, False):
        path = collect_round(_Still(opens), "UR5ePegInsertion-v1", tmp_path / str(opens), 1, episodes=1,
                             camera_size=32)
        with h5py.File(path, "r") as f:
            lengths[opens] = len(f["traj_0"]["actions"])
    assert lengths[True] < 40 and lengths[False] == 150, lengths
