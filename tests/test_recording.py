"""EpisodeRecorder on a real task: what evaluation writes is what the web app reads."""

import numpy as np
import torch
from tensordict import TensorDict

from bvcf.data.recording import EpisodeRecorder, load_recording
from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.rollout import run_episode
from bvcf.tasks.disturbances import EVENTS


class ConstantPolicy:
    """Descends with the gripper open, reporting a fixed vision weight and uniform attention."""

    def reset(self, env_ids=None):
        pass

    def act(self, obs):
        b = obs.batch_size[0]
        action = torch.zeros(b, 7)
        action[:, 2], action[:, 6] = -0.2, 1.0
        return TensorDict(action=action, w_v=torch.full((b,), 0.25), attention=torch.full((b, 2, 4, 4), 0.25),
                          batch_size=[b])


def test_recorder_captures_state_bodies_images_events_and_diagnostics(tmp_path):
    env = ManiSkillTorchRLEnv("UR5eDynamicOps-v1", camera_size=32, seed=3)
    recorder = EpisodeRecorder(env, dict(method="constant", task="UR5eDynamicOps-v1", seed=3), image_stride=4)
    success, _, steps = run_episode(env, ConstantPolicy(), 3, recorder=recorder, should_stop=lambda: recorder.step >= 10)
    recording = recorder.finish()
    env.close()
    assert steps == 10 and len(recording) == 10 and not success
    path = recording.save(tmp_path / "recordings" / "r.h5")
    loaded = load_recording(path)
    assert loaded.qpos.shape == (10, 8) and loaded.action.shape == (10, 7)
    assert loaded.tcp[-1, 2] < loaded.tcp[0, 2] - 0.1  # it went down, as commanded (a step late: moderate delays)
    names = {o.name for o in loaded.objects}
    assert {"table", "goal_marker"} <= names and "floor" not in names
    assert all(o.poses.shape == (10, 7) for o in loaded.objects)
    assert set(loaded.events) == set(EVENTS)
    np.testing.assert_allclose(loaded.diagnostics["w_v"], 0.25)
    assert loaded.diagnostics["attention"].shape == (10, 2, 4, 4)
    for camera in ("wrist_camera", "scene_camera"):
        images = loaded.images[camera]
        np.testing.assert_array_equal(images.steps, [0, 4, 8])
        assert images.rgb.shape == (3, 32, 32, 3) and images.depth.dtype == np.uint16
    assert loaded.path_deviation[0] < 1.0 < loaded.path_deviation[-1] + 1.0
    assert {"path_deviation", "peak_contact_force", "control_dt", "joint_names"} <= set(loaded.meta)


def test_a_schema_1_recording_reads_its_trajectory_error_as_the_path_deviation(tmp_path):
    """Schema 1 called the distance to the reference path ``trajectory_error``, the name the tables give the
    time-aligned error; schema 2 calls it ``path_deviation`` and still reads the older files."""
    import json

    import h5py
    from test_web import synthetic_recording

    path = synthetic_recording("bvcf").save(tmp_path / "new.h5")
    with h5py.File(path, "r+") as f:
        f.attrs["schema"] = 1
        meta = json.loads(f.attrs["meta"])
        meta["trajectory_error"] = meta.pop("path_deviation")
        f.attrs["meta"] = json.dumps(meta)
        f.move("path_deviation", "trajectory_error")
    old = load_recording(path)
    assert old.meta["path_deviation"] == 8.0 and "trajectory_error" not in old.meta
    np.testing.assert_allclose(old.path_deviation, synthetic_recording("bvcf").path_deviation)


def test_the_tasks_report_the_path_deviation_under_its_own_name():
    import gymnasium as gym

    import bvcf.tasks  # noqa: F401

    env = gym.make("UR5eGrasp-v1", obs_mode="state", num_envs=1)
    env.reset(seed=0)
    _, _, _, _, info = env.step(torch.zeros(1, 7))
    env.close()
    assert "path_deviation" in info and "trajectory_error" not in info
