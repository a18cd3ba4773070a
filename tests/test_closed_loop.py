"""The closed-loop regression test: BVCF, trained by ``bvcf.train`` on a handful of demonstrations in a narrowed
grasp setting (one small cube near the workspace centre, 32 x 32 images), grasps held-out seeds; a policy that
outputs the demonstrations' mean action, in the same setting on the same seeds, grasps none."""

import dataclasses

import torch
from tensordict import TensorDict

from bvcf.data.collect import CollectConfig, collect
from bvcf.data.dataset import load_demonstrations
from bvcf.rollout import evaluate_policy
from bvcf.train import TrainConfig, train

SETTING = dict(objects=("cube_small",), pose_scale=0.25)
HELD_OUT = dict(episodes=6, seed_start=100_000, camera_size=32)


class MeanAction(torch.nn.Module):
    """The floor a learned policy must beat: the demonstrations' mean command at every step."""

    def __init__(self, action: torch.Tensor):
        super().__init__()
        self.action = action

    def reset(self, env_ids=None) -> None:
        pass

    def act(self, obs: TensorDict) -> TensorDict:
        return TensorDict(action=self.action.expand(obs.batch_size[0], -1).clone(), batch_size=obs.batch_size)


def test_bvcf_trained_on_ten_demonstrations_grasps_held_out_seeds_and_the_mean_action_does_not(tmp_path):
    demos = collect(CollectConfig(task="UR5eGrasp-v1", episodes=10, obs_mode="rgbd", camera_size=32,
                                  out=tmp_path / "demos", action_noise=0.05, **SETTING)).trajectory_path
    config = dataclasses.replace(TrainConfig(), demo_path=demos, camera_size=32, epochs=400, eval_episodes=0,
                                 run_dir=tmp_path / "run", **SETTING)
    policy = train(config)["policy"]
    learned = evaluate_policy(policy, "UR5eGrasp-v1", progress=False, task_options=SETTING, **HELD_OUT)
    mean = load_demonstrations(demos)["action"].float().mean(0)
    floor = evaluate_policy(MeanAction(mean), "UR5eGrasp-v1", progress=False, task_options=SETTING, **HELD_OUT)
    assert floor["successes"] == 0, floor
    assert learned["successes"] >= 4, learned
