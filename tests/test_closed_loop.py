"""The closed-loop regression test: a learned method (DVS), trained by ``bvcf.train`` on 20 demonstrations in a
narrowed grasp setting (one small cube near the workspace centre, 32 x 32 images), picks the cube up on most
held-out seeds; a policy that outputs the demonstrations' mean action, on the same seeds, picks up none.

The criterion is the lift (the cube 5 cm above the table in the jaws at some step), not the task's full success,
which also asks for 0.5 s of stillness: at this budget DVS lifts 6 of 8 and holds still on 2 (measured), and a
test on so few trials must not hinge on the stillness."""

import dataclasses

import torch
from tensordict import TensorDict

from bvcf.data.demonstrations import CollectConfig, collect
from bvcf.data.dataset import load_demonstrations
from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.rollout import run_episode
from bvcf.tasks.grasp import LIFT_HEIGHT
from bvcf.train import TrainConfig, train

SETTING = dict(objects=("cube_small",), pose_scale=0.25)
SEEDS = range(90_000, 90_008)  # validation seeds (bvcf.seeds)


class MeanAction(torch.nn.Module):
    """The floor a learned policy must beat: the demonstrations' mean command at every step."""

    def __init__(self, action: torch.Tensor):
        super().__init__()
        self.action = action

    def reset(self, env_ids=None) -> None:
        pass

    def act(self, obs: TensorDict) -> TensorDict:
        return TensorDict(action=self.action.expand(obs.batch_size[0], -1).clone(), batch_size=obs.batch_size)


def lifts(policy) -> int:
    """On how many of ``SEEDS`` the policy lifts the cube ``LIFT_HEIGHT`` above its resting height in the jaws."""
    env = ManiSkillTorchRLEnv("UR5eGrasp-v1", camera_size=32, seed=SEEDS[0], **SETTING)
    base = env.maniskill_env.unwrapped
    count = 0
    for seed in SEEDS:
        lifted = []

        def on_step(t):
            high = float(base.obj.pose.p[0, 2]) >= float(base.object_half_heights[0]) + LIFT_HEIGHT
            lifted.append(high and bool(base.agent.is_grasping(base.obj)[0]))

        run_episode(env, policy, seed, on_step=on_step)
        count += any(lifted)
    env.close()
    return count


def test_dvs_trained_on_twenty_demonstrations_lifts_held_out_cubes_and_the_mean_action_does_not(tmp_path):
    demos = collect(CollectConfig(task="UR5eGrasp-v1", episodes=20, obs_mode="rgbd", camera_size=32,
                                  out=tmp_path / "demos", action_noise=0.05, hold_steps=20, **SETTING)).trajectory_path
    config = dataclasses.replace(TrainConfig(), method="dvs", demo_path=demos, dagger_rounds=0, camera_size=32, epochs=250,
                                 eval_episodes=0, run_dir=tmp_path / "run", **SETTING)
    policy = train(config)["policy"].eval()
    mean = load_demonstrations(demos)["action"].float().mean(0)
    assert lifts(MeanAction(mean)) == 0
    assert lifts(policy) >= len(SEEDS) // 2
