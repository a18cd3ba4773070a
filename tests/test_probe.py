"""The input probe tells a policy that reads the image from one that reads the arm's state."""

import math

import pytest
import torch
from tensordict import TensorDict
from test_model import fake_batch

from bvcf.policy_interface import Policy
from bvcf.model.policy import BVCFPolicy
from bvcf.probe import (WithExpertPart, estimate_misses, yaw_misses, partner_index, probe, swap_sensitivities,
                        true_visual_target)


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


def test_the_true_target_stands_in_for_bvcfs_estimate_only_within_and_only_for_bvcf():
    torch.manual_seed(0)
    policy = BVCFPolicy().eval()
    obs = _states(seeds=2, steps=1)
    own = policy.act(obs)["visual_target"]
    truth = torch.tensor([[0.1, -0.2, 0.03], [-0.05, 0.1, 0.04]])
    policy.reset()
    with true_visual_target(policy, lambda: truth):
        replaced = policy.act(obs)
    torch.testing.assert_close(replaced["visual_target"], truth)
    policy.reset()
    torch.testing.assert_close(policy.act(obs)["visual_target"], own)  # the policy's own again outside
    with pytest.raises(ValueError, match="BVCF's visual estimate"):
        with true_visual_target(_Reads("rgb"), lambda: truth):
            pass


def test_the_live_servo_target_is_the_label_the_demonstrations_carry(tmp_path):
    """The probe's true target and the scaffold's training label are one quantity: on insertion, the TCP
    position that puts the peg's tip on the hole, from the live state and from the recorded one alike."""
    from bvcf.data.dataset import load_demonstrations
    from bvcf.data.demonstrations import CollectConfig, collect
    from bvcf.envs import ManiSkillTorchRLEnv

    demos = collect(CollectConfig(task="UR5ePegInsertion-v1", episodes=1, obs_mode="rgbd", camera_size=32,
                                  out=tmp_path)).trajectory_path
    label = load_demonstrations(demos)["target_position"][0]
    env = ManiSkillTorchRLEnv("UR5ePegInsertion-v1", camera_size=32, seed=0)
    env.reset()
    live = env.maniskill_env.unwrapped.servo_target()[0]
    env.close()
    torch.testing.assert_close(live, label, atol=1e-5, rtol=0)


class _Fixed(Policy):
    """The same command at every step; remembers what it was told was executed."""

    def __init__(self, action):
        super().__init__()
        self.action, self.told = action, None

    def reset(self, env_ids=None):
        self.told = None

    def act(self, obs):
        return TensorDict(action=self.action.expand(obs.batch_size[0], 7).clone(), batch_size=obs.batch_size)

    def executed(self, action):
        self.told = action.clone()


class _Expert:
    def __init__(self, action):
        self.action, self.resets = action, 0

    def reset(self):
        self.resets += 1

    def act(self):
        return self.action.clone()


@pytest.mark.parametrize("part, taken", [("translation", slice(0, 3)), ("rotation", slice(3, 6))])
def test_an_expert_part_replaces_that_part_of_each_command_and_the_policy_hears_what_ran(part, taken):
    own, expert = torch.full((1, 7), 0.5), _Expert(torch.full((1, 7), -0.25))
    actor = WithExpertPart(_Fixed(own), expert, part)
    actor.reset()
    action = actor.act(TensorDict(batch_size=[1]))["action"]
    expected = own.clone()
    expected[:, taken] = -0.25
    torch.testing.assert_close(action, expected)
    torch.testing.assert_close(actor.policy.told, expected)
    assert expert.resets == 1


def test_the_probe_refuses_an_unknown_expert_part_before_it_runs_anything(tmp_path):
    from bvcf.probe import ProbeConfig

    with pytest.raises(ValueError, match="unknown --expert-parts.*valid: translation, rotation"):
        probe(ProbeConfig(checkpoint=tmp_path / "none.pt", expert_parts=("gripper",)))


def test_the_closed_loop_probe_runs_under_one_knob_alone_and_refuses_an_unknown_one(tmp_path, monkeypatch):
    import bvcf.envs
    from bvcf.probe import ProbeConfig, closed_loop_successes
    from bvcf.tasks.disturbances import PRESETS

    made = []

    class Built(Exception):
        pass

    def fake_env(task, camera_size, seed, disturbance=None):
        made.append(disturbance)
        raise Built

    monkeypatch.setattr(bvcf.envs, "ManiSkillTorchRLEnv", fake_env)
    for knob in (None, "calibration_rotation"):
        with pytest.raises(Built):
            closed_loop_successes(None, "UR5ePegInsertion-v1", [90000], 32, knob=knob)
    assert made[0] is None
    assert made[1].camera_rotation_jitter_deg == PRESETS["strong"].camera_rotation_jitter_deg
    assert made[1].camera_position_jitter_mm == 0 and made[1].action_delay_steps == 0
    with pytest.raises(ValueError, match="unknown knob 'wind'"):
        probe(ProbeConfig(checkpoint=tmp_path / "none.pt", knob="wind"))


def test_the_estimate_miss_is_measured_across_near_the_target_and_is_zero_for_the_true_target():
    """On recorded steps, the miss counts only the steps with the TCP at most 4 cm above the label, across (a
    3-4-5 mm miss is 5 mm whatever the height), and the true target misses by nothing."""
    torch.manual_seed(0)
    policy = BVCFPolicy().eval()
    obs = _states(seeds=4, steps=2)
    label = obs["tcp_pose"][:, :3].clone()
    label[:5, 2] -= 0.02  # the TCP 2 cm above: near
    label[5:, 2] -= 0.3  # 30 cm above: the approach
    steps = TensorDict(observation=obs, target_position=label, batch_size=obs.batch_size)
    figures = estimate_misses(policy, steps)
    assert figures["near steps"] == 5 and figures["estimate near median"] > 1.0
    shifted = label.clone()
    shifted[:, :2] += torch.tensor([0.003, 0.004])
    with true_visual_target(policy, lambda: shifted):
        true = estimate_misses(policy, steps)
    assert true["estimate near median"] == pytest.approx(5.0, abs=1e-3)
    assert true["estimate median"] == pytest.approx(5.0, abs=1e-3)
    with pytest.raises(ValueError, match="BVCF's visual estimate"):
        estimate_misses(_Reads("rgb"), steps)
    with pytest.raises(ValueError, match="target_position"):
        estimate_misses(policy, TensorDict(observation=obs, batch_size=obs.batch_size))


def test_the_yaw_miss_wraps_at_the_bodys_symmetry_and_keeps_its_sign():
    """A square peg turned by 44 degrees where 46 are wanted is 2 degrees off, and by -44 where 44 are wanted
    (the same pose, a quarter turn apart) nothing; the signed median shows a bias the servo would follow."""
    period = math.pi / 2
    label = torch.deg2rad(torch.tensor([46.0, 44.0, 1.0, 1.0]))
    turn = torch.deg2rad(torch.tensor([44.0, -46.0, 2.5, 2.5]))
    near = torch.tensor([True, True, True, False])
    figures = yaw_misses(turn, label, period, near)
    assert figures["yaw near median"] == pytest.approx(1.5, abs=1e-4)
    assert figures["yaw near signed median"] == pytest.approx(0.0, abs=1e-4)  # -2, 0 and +1.5: the middle one
    assert figures["yaw median"] == pytest.approx(1.5, abs=1e-4)
    assert figures["yaw label near median"] == pytest.approx(44.0, abs=1e-4)  # 46, 44 and 1 near the target
    biased = yaw_misses(label + math.radians(1.0), label, period, near)
    assert biased["yaw near signed median"] == pytest.approx(1.0, abs=1e-4)
    assert yaw_misses(label, label, period, near)["yaw near p90"] == pytest.approx(0.0, abs=1e-4)
    assert yaw_misses(label, label, period, near)["yaw near gain"] == pytest.approx(1.0, abs=1e-6)
    small = torch.deg2rad(torch.tensor([2.0, -1.0, 0.5, 3.0]))
    assert yaw_misses(small / 2, small, period, near)["yaw near gain"] == pytest.approx(0.5, abs=1e-6)
    assert yaw_misses(small * 0, small, period, near)["yaw near gain"] == pytest.approx(0.0, abs=1e-6)
    # a quarter turn off is the same pose: it is seen as the label's, not as a gain of its own
    assert yaw_misses(small + period, small, period, near)["yaw near gain"] == pytest.approx(1.0, abs=1e-5)


def test_the_roll_response_is_one_for_a_head_that_reads_the_pictures_turn_and_zero_for_one_that_does_not():
    """``yaw near roll response``: turning the whole picture turns what a head reading outlines sees one for one
    (in size), and a head that sees no turn in the picture answers nothing."""
    from types import SimpleNamespace

    from bvcf.probe import yaw_roll_response

    size = 64
    rgb = torch.zeros(3, size, size, 3, dtype=torch.uint8)
    rgb[:, 30:34, 8:56] = 255  # a bar through the principal point, its long side along the image's u axis
    intrinsic = torch.eye(3).expand(3, 3, 3).clone()
    intrinsic[..., 0, 2], intrinsic[..., 1, 2] = 32.0, 32.0
    obs = TensorDict(rgb=rgb, depth=torch.zeros(3, size, size, 1, dtype=torch.int16), intrinsic=intrinsic,
                     batch_size=[3])

    def orientation(o):  # rad: the bright pixels' principal axis, from their second moments
        out = []
        for image in o["rgb"][..., 0]:
            v, u = (image > 100).nonzero().double().T
            du, dv = u - u.mean(), v - v.mean()
            out.append(0.5 * torch.atan2(2 * (du * dv).mean(), (du * du).mean() - (dv * dv).mean()))
        return torch.stack(out)

    reader = SimpleNamespace(yaw_head=SimpleNamespace(period=math.pi / 2),
                             _perceive=lambda o: {"yaw_turn": orientation(o)})
    blind = SimpleNamespace(yaw_head=SimpleNamespace(period=math.pi / 2),
                            _perceive=lambda o: {"yaw_turn": torch.zeros(o.batch_size[0])})
    assert yaw_roll_response(reader, obs).abs().sub(1.0).abs().max() < 0.15
    assert yaw_roll_response(blind, obs).abs().max() == 0
