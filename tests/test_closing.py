"""``python -m bvcf.closing``: where a grasp policy closes the gripper, from its recordings."""

import numpy as np
import pytest

from bvcf.closing import ClosingConfig, main
from bvcf.data.recording import Recording, SceneObject

STEPS = 10


def _recording(folder, seed, close_at, body="sphere-0", object_height=0.02):
    """A descent from 10 cm above the object at 1 cm a step (command -0.1), closing at ``close_at`` (None:
    never), with a visual estimate 5 mm above the object."""
    tcp = np.zeros((STEPS, 7), np.float32)
    tcp[:, 2] = object_height + 0.1 - 0.01 * np.arange(STEPS)
    action = np.zeros((STEPS, 7), np.float32)
    action[:, 2], action[:, 6] = -0.1, 1.0
    if close_at is not None:
        action[close_at:, 6] = -1.0
    poses = np.tile(np.array([0.0, 0.0, object_height, 1, 0, 0, 0], np.float32), (STEPS, 1))
    table = SceneObject("table", np.zeros((8, 3)), np.zeros((12, 3), np.int32), np.ones(4), np.zeros((STEPS, 7)))
    thing = SceneObject(body, np.zeros((8, 3)), np.zeros((12, 3), np.int32), np.ones(4), poses)
    target = poses[:, :3] + np.array([0, 0, 0.005], np.float32)
    success = np.zeros(STEPS, bool)
    success[-1] = close_at is not None
    recording = Recording(meta=dict(method="p", task="UR5eGrasp-v1", disturbance="none", seed=seed),
                          qpos=np.zeros((STEPS, 8)), tcp=tcp, ft_wrench=np.zeros((STEPS, 6)), action=action,
                          path_deviation=np.zeros(STEPS), success=success, reference_path=np.zeros((2, 3)),
                          robot_base=np.array([0, 0, 0, 1, 0, 0, 0.0]), diagnostics=dict(visual_target=target),
                          objects=[table, thing])
    return recording.save(folder / f"p__UR5eGrasp-v1__none__seed{seed}.h5")


def test_the_close_height_the_estimate_and_the_descent_are_read_per_object(tmp_path):
    _recording(tmp_path, 1, close_at=8)  # 20 mm above
    _recording(tmp_path, 2, close_at=6)  # 40 mm above
    _recording(tmp_path, 3, close_at=None, body="bar-0")
    closes = main(ClosingConfig(folders=(tmp_path,), out=tmp_path / "closing.md"))
    spheres = [c for c in closes if c["kind"] == "sphere"]
    assert [round(c["dz"]) for c in spheres] == [20, 40]
    assert all(c["estimate_dz"] == pytest.approx(5.0, abs=0.01) for c in spheres)
    text = (tmp_path / "closing.md").read_text()
    assert "| sphere | 2 | 2 | 2 | 30.0 +- 10.0 |" in text
    assert "| bar | 1 | 0 | 0 | - |" in text
    assert "| 20-40 | 3 | -0.100 |" in text  # before the closes: 30 mm of the first sphere, 30 and 20 of the bar


def test_a_folder_without_recordings_is_refused_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        main(ClosingConfig(folders=(tmp_path,)))
