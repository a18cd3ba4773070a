"""`make first-run`'s path: the robot in its scene, an RGB-D frame and a short motion, written to the run folder."""

import json

import numpy as np

from bvcf.first_run import FirstRunConfig, main, square_waypoints


def test_square_waypoints_close_the_loop():
    start = np.array([0.1, -0.2, 0.3])
    points = square_waypoints(start, side=0.1, steps_per_side=4)
    assert len(points) == 16
    np.testing.assert_allclose(points[-1], start)
    np.testing.assert_allclose(points[:, 2], 0.3)
    np.testing.assert_allclose(points.max(0)[:2] - start[:2], [0.1, 0.1])


def test_first_run_writes_frame_motion_and_summary(tmp_path):
    summary = main(FirstRunConfig(run_dir=tmp_path, resolution=64, steps_per_side=3))
    for name in ("rgbd.png", "frames.npz", "motion.csv", "motion.png", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0
    frames = np.load(tmp_path / "frames.npz")
    assert frames["wrist_camera_depth_mm"].dtype == np.int16
    assert frames["scene_camera_rgb"].shape == (64, 64, 3)
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 12
    assert summary["final_tracking_error_mm"] < 2.0
