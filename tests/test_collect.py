"""bvcf.collect: ManiSkill trajectory files that load, replay to success, resume after a crash, refuse to mix."""

import json
import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch

import bvcf  # noqa: F401
from bvcf.data.demonstrations import CollectConfig, collect
from bvcf.tasks.experts import EXPERTS
from mani_skill.trajectory.utils import dict_to_list_of_dicts

TASK = "UR5ePegInsertion-v1"


@pytest.fixture(scope="module")
def rgbd_collection(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    result = collect(CollectConfig(task=TASK, episodes=2, obs_mode="rgbd", camera_size=32, out=out))
    return result


def test_file_holds_the_expert_actions_and_images(rgbd_collection):
    path = rgbd_collection.trajectory_path
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == TASK and len(meta["episodes"]) == 2
    env = gym.make(TASK, **meta["env_info"]["env_kwargs"])
    expert = EXPERTS[TASK](env)
    with h5py.File(path, "r") as h5:
        for episode in meta["episodes"]:
            group = h5[f"traj_{episode['episode_id']}"]
            actions = group["actions"][:]
            assert actions.shape == (episode["elapsed_steps"], 7) and episode["success"]
            rgb = group["obs"]["sensor_data"]["wrist_camera"]["rgb"]
            assert rgb.shape == (episode["elapsed_steps"] + 1, 32, 32, 3) and rgb.dtype == np.uint8
            env.reset(**episode["reset_kwargs"])
            expert.reset()
            for recorded in actions:  # the expert, run again from the same seed, acts the same
                action = expert.act()
                np.testing.assert_allclose(action[0].numpy(), recorded, atol=1e-5)
                env.step(action)
    env.close()


def test_replaying_the_actions_from_the_first_state_succeeds(rgbd_collection):
    path = rgbd_collection.trajectory_path
    meta = json.loads(path.with_suffix(".json").read_text())
    env = gym.make(TASK, obs_mode="state_dict", control_mode=meta["env_info"]["env_kwargs"]["control_mode"])
    with h5py.File(path, "r") as h5:
        for episode in meta["episodes"]:
            group = h5[f"traj_{episode['episode_id']}"]
            env.reset(**episode["reset_kwargs"])
            states = dict_to_list_of_dicts({k: v for k, v in _h5_dict(group["env_states"]).items()})
            env.unwrapped.set_state_dict({k: _batched(v) for k, v in states[0].items()})
            for action in group["actions"][:]:
                _, _, _, _, info = env.step(torch.as_tensor(action)[None])
            assert bool(info["success"][0])
    env.close()


def _h5_dict(group):
    return {k: _h5_dict(v) if isinstance(v, h5py.Group) else v[:] for k, v in group.items()}


def _batched(tree):
    if isinstance(tree, dict):
        return {k: _batched(v) for k, v in tree.items()}
    return torch.as_tensor(tree)[None]


def test_refuses_an_incompatible_folder_unless_overwrite(rgbd_collection, tmp_path):
    folder = rgbd_collection.trajectory_path.parent
    with pytest.raises(FileExistsError, match="--overwrite"):
        collect(CollectConfig(task=TASK, episodes=1, obs_mode="state", out=folder))
    (tmp_path / "trajectory.other.h5").write_text("not ours")
    with pytest.raises(FileExistsError, match="different collection"):
        collect(CollectConfig(task=TASK, episodes=1, out=tmp_path))
    result = collect(CollectConfig(task=TASK, episodes=1, out=tmp_path, overwrite=True))
    assert result.kept == 1 and not (tmp_path / "trajectory.other.h5").exists()


def test_unknown_task_lists_our_ids(tmp_path):
    with pytest.raises(ValueError, match="UR5eGrasp-v1"):
        collect(CollectConfig(task="PickCube-v1", episodes=1, out=tmp_path))


def test_a_killed_collection_resumes_without_losing_or_repeating_episodes(tmp_path):
    command = [sys.executable, "-m", "bvcf.collect", "--task", TASK, "--episodes", "6", "--out", str(tmp_path)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = tmp_path / "collect_manifest.json"
    deadline = time.time() + 120
    while time.time() < deadline and process.poll() is None:
        if manifest.exists() and len(json.loads(manifest.read_text())["attempts"]) >= 2:
            break
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert len(json.loads(manifest.read_text())["attempts"]) < 6, "the collection ended before it was killed"

    result = collect(CollectConfig(task=TASK, episodes=6, out=tmp_path))
    meta = json.loads(result.trajectory_path.with_suffix(".json").read_text())
    seeds = [episode["reset_kwargs"]["seed"] for episode in meta["episodes"]]
    assert sorted(seeds) == list(range(6))
    with h5py.File(result.trajectory_path, "r") as h5:
        assert sorted(h5.keys()) == sorted(f"traj_{e['episode_id']}" for e in meta["episodes"])
    assert [p.name for p in tmp_path.glob("*.part*")] == []


def test_peg_demonstrations_carry_the_turn_the_expert_servoes_on(tmp_path):
    """``target_yaw_error`` (from the recorded hole and peg poses) is the turn whose fraction the expert's
    rotation command is: what BVCF's yaw servo learns to estimate from the images."""
    from bvcf.data.dataset import load_demonstrations

    path = collect(CollectConfig(task="UR5ePegInsertion-v1", episodes=2, obs_mode="rgbd", camera_size=32,
                                 out=tmp_path)).trajectory_path
    steps = load_demonstrations(path, "UR5ePegInsertion-v1")
    turn, rotation = steps["target_yaw_error"], steps["action"][:, 5]
    assert float(turn.abs().max()) <= np.pi / 4 + 1e-6  # modulo the square peg's quarter turn
    unclipped = (rotation.abs() > 0.05) & (rotation.abs() < 0.95)
    assert int(unclipped.sum()) >= 2
    torch.testing.assert_close(rotation[unclipped], -0.5 * turn[unclipped] / 0.1, atol=1e-4, rtol=0)


def _episodes(result) -> list:
    meta = json.loads(result.trajectory_path.with_suffix(".json").read_text())
    with h5py.File(result.trajectory_path, "r") as f:
        return [(ep["reset_kwargs"]["seed"], f[f"traj_{ep['episode_id']}"]["actions"][:].tolist(),
                 f[f"traj_{ep['episode_id']}"]["expert_actions"][:].tolist()) for ep in meta["episodes"]]


def test_a_collection_in_two_worker_processes_is_the_single_env_collection(tmp_path):
    def run(num_envs: int):
        config = CollectConfig(task="UR5eGrasp-v1", episodes=3, obs_mode="state", disturbance="strong",
                               action_noise=0.05, out=tmp_path / f"n{num_envs}", num_envs=num_envs)
        result = collect(config)
        return result, json.loads((config.out / "collect_manifest.json").read_text())["attempts"]

    (one, tried_one), (two, tried_two) = run(1), run(2)
    assert (two.kept, two.attempted) == (one.kept, one.attempted) == (3, 3)
    assert _episodes(two) == _episodes(one)
    assert tried_two == tried_one  # a seed past the single-env run's last is not in the manifest
    assert [p.name for p in two.trajectory_path.parent.glob("*.h5")] == [two.trajectory_path.name]
    with pytest.raises(ValueError, match="--num-envs"):
        collect(CollectConfig(task="UR5eGrasp-v1", episodes=1, num_envs=0, out=tmp_path / "bad"))
