"""A seed fixes an episode whatever is rendered or recorded: the privileged expert's TCP path at the strong
disturbance level is the same with and without the scene camera, and with and without a recording."""

import numpy as np
import pytest

from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.rollout import PrivilegedExpertPolicy, record_episode, run_episode

TASK = "UR5eGrasp-v1"
SEEDS = (3, 7)
STEPS = 40  # 2 s of control, the expert still grasping: time at strong for pushes, light drift and the occluder


def _path(scene_camera: bool, seed: int, folder=None) -> np.ndarray:
    """The expert's TCP positions over the first ``STEPS`` control steps of ``seed``, recorded under ``folder``
    when one is given."""
    env = ManiSkillTorchRLEnv(TASK, camera_size=32, disturbance="strong", seed=seed, scene_camera=scene_camera)
    try:
        policy, positions, steps = PrivilegedExpertPolicy(env), [], []
        stop = lambda: len(steps) >= STEPS  # noqa: E731
        if folder is None:
            run_episode(env, policy, seed, positions=positions, on_step=steps.append, should_stop=stop)
        else:
            record_episode(env, policy, seed, folder, dict(method="expert", task=TASK), disturbance="strong",
                           positions=positions, on_step=steps.append, should_stop=stop)
        return np.stack(positions)
    finally:
        env.close()


@pytest.mark.parametrize("seed", SEEDS)
def test_the_scene_camera_and_the_recording_leave_the_episode_unchanged(seed, tmp_path):
    bare = _path(scene_camera=False, seed=seed)
    with_camera = _path(scene_camera=True, seed=seed)
    recorded = _path(scene_camera=True, seed=seed, folder=tmp_path)
    assert len(bare) == STEPS
    np.testing.assert_array_equal(with_camera, bare, err_msg="the scene camera changed the episode")
    np.testing.assert_array_equal(recorded, with_camera, err_msg="recording changed the episode")


def test_an_evaluation_in_worker_processes_runs_the_episodes_of_one_process(tmp_path):
    """``evaluate_policy(workers=2)``: each seed's episode, a learned policy's actions included, is the one a
    single process runs."""
    import h5py
    import torch

    from bvcf.model.policy import BVCFPolicy
    from bvcf.rollout import evaluate_policy
    from bvcf.scaffold import task_scaffold, with_scaffold

    torch.manual_seed(0)
    policy = with_scaffold(BVCFPolicy(), task_scaffold(TASK))
    actions = {}
    for workers in (1, 2):
        folder = tmp_path / f"workers{workers}"
        result = evaluate_policy(policy, TASK, 2, 90000, 32, record_dir=folder, meta=dict(method="bvcf"),
                                 progress=False, workers=workers)
        assert result["episodes"] == 2
        actions[workers] = {path.name: h5py.File(path)["action"][:] for path in sorted(folder.glob("*.h5"))}
    assert len(actions[1]) == 2 and actions[1].keys() == actions[2].keys()
    for name, executed in actions[1].items():
        np.testing.assert_array_equal(actions[2][name], executed, err_msg=name)
    with pytest.raises(ValueError, match="workers"):
        evaluate_policy(policy, TASK, 1, 90000, 32, workers=0)


def test_episodes_side_by_side_are_the_single_env_episodes_of_a_learned_policy_bit_for_bit():
    """``run_episodes(num_envs=2)`` (``bvcf.evaluate --num-envs 2``): each seed's TCP path under a learned policy
    is exactly the one the single-env loop gives; three seeds, so that one row starts a seed beside another."""
    import torch

    from bvcf.batched_rollout import EnvSpec, run_episodes
    from bvcf.model.policy import BVCFPolicy
    from bvcf.scaffold import task_scaffold, with_scaffold

    torch.manual_seed(0)
    policy = with_scaffold(BVCFPolicy(), task_scaffold(TASK)).eval()
    spec, seeds = EnvSpec(TASK, 32), [90000, 90001, 90002]
    one = {r.seed: r.positions for r in run_episodes(spec, seeds, policy, num_envs=1)}
    two = {r.seed: r.positions for r in run_episodes(spec, seeds, policy, num_envs=2)}
    assert sorted(two) == seeds
    for seed in seeds:
        np.testing.assert_array_equal(two[seed], one[seed], err_msg=f"seed {seed}")
