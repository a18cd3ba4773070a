"""``python -m bvcf.entry``: how the peg meets the hole, from insertion recordings."""

import math

import numpy as np
import pytest

from bvcf.data.recording import Recording, SceneObject
from bvcf.entry import EntryConfig, main
from bvcf.tasks.peg_insertion import HOLE_DEPTH, PEG_HALF_LENGTH

STEPS = 12
HOLE = np.array([0.1, -0.05, 0.0])


def _quaternion(yaw_deg: float) -> list[float]:
    """wxyz of a turn about the vertical."""
    half = math.radians(yaw_deg) / 2
    return [math.cos(half), 0.0, 0.0, math.sin(half)]


def _recording(folder, seed, across_mm=0.0, yaw_deg=0.0, inserted=True, slips=False, head_turn_deg=None):
    """The peg held upright, its tip descending from 30 mm above the rim at 5 mm a step, ``across_mm`` off the
    hole's axis along the hole's x and turned by ``yaw_deg`` against it (the hole itself turned by 30 degrees);
    with ``slips`` it rises 20 mm in the hand over the last steps, pushed by the rim; ``head_turn_deg``: the
    policy's yaw head says the peg must still turn by this much."""
    hole_q = _quaternion(30.0)
    across = np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0]) * across_mm / 1000
    tip_z = HOLE_DEPTH + 0.03 - 0.005 * np.arange(STEPS)
    peg = np.zeros((STEPS, 7), np.float32)
    peg[:, :3] = HOLE + across
    peg[:, 2] = tip_z + PEG_HALF_LENGTH
    peg[:, 3:] = _quaternion(30.0 + yaw_deg)
    tcp = peg.copy()
    tcp[:, 2] += 0.035  # the hand 35 mm above the peg's centre
    if slips:
        tcp[-4:, 2] -= np.linspace(0.005, 0.02, 4)
    wrench = np.zeros((STEPS, 6), np.float32)
    wrench[-3:, 2] = 0.0 if inserted else 300.0
    success = np.zeros(STEPS, bool)
    success[-1] = inserted
    mesh = dict(vertices=np.zeros((8, 3)), faces=np.zeros((12, 3), np.int32), color=np.ones(4))
    objects = [SceneObject("hole_fixture", poses=np.tile(np.array([*HOLE, *hole_q], np.float32), (STEPS, 1)), **mesh),
               SceneObject("peg", poses=peg, **mesh), SceneObject("table", poses=np.zeros((STEPS, 7)), **mesh)]
    recording = Recording(meta=dict(method="p", task="UR5ePegInsertion-v1", disturbance="none", seed=seed),
                          qpos=np.zeros((STEPS, 8)), tcp=tcp, ft_wrench=wrench, action=np.zeros((STEPS, 7)),
                          path_deviation=np.zeros(STEPS), success=success, reference_path=np.zeros((2, 3)),
                          robot_base=np.array([0, 0, 0, 1, 0, 0, 0.0]), objects=objects,
                          diagnostics={} if head_turn_deg is None else
                          dict(yaw_turn=np.full((STEPS, 1), math.radians(head_turn_deg), np.float32)))
    return recording.save(folder / f"p__UR5ePegInsertion-v1__none__seed{seed}.h5")


def test_the_entry_offset_turn_fit_and_slip_are_read_in_the_holes_frame(tmp_path):
    _recording(tmp_path, 1, across_mm=0.5, yaw_deg=1.0, head_turn_deg=-0.7)  # inside the clearance: fits
    _recording(tmp_path, 2, across_mm=0.5, yaw_deg=-87.0, inserted=False, slips=True)  # 3 degrees off a quarter turn
    _recording(tmp_path, 3, across_mm=1.5, inserted=False)  # beyond the clearance
    entries = main(EntryConfig(folders=(tmp_path,), out=tmp_path / "entry.md"))
    first, turned, across = entries
    assert [e["step"] for e in entries] == [6, 6, 6]  # the first step less than 5 mm above the rim
    assert first["offset_mm"] == pytest.approx(0.5, abs=1e-3) and first["yaw_deg"] == pytest.approx(1.0, abs=1e-3)
    assert first["fits"] and first["tilt_deg"] == pytest.approx(0.0, abs=1e-3) and first["slip_mm"] < 1e-3
    assert first["yaw_head_miss_deg"] == pytest.approx(0.3, abs=1e-3)  # it says turn back 0.7 where 1.0 is due
    assert turned["yaw_head_miss_deg"] is None  # not recorded
    assert turned["yaw_deg"] == pytest.approx(3.0, abs=1e-3) and not turned["fits"]  # 0.5 + 12.5 (cos + sin - 1) > 1 mm
    assert turned["slip_mm"] == pytest.approx(20.0, abs=1e-3) and turned["peak_wrench_n"] == pytest.approx(300.0)
    assert across["offset_mm"] == pytest.approx(1.5, abs=1e-3) and not across["fits"]
    text = (tmp_path / "entry.md").read_text()
    assert "| inserted | 1 | 1 | 1 | 0.50 | 1.00 | 0.30 | 0.00 | 0.00 | 0.00 |" in text
    assert "Fitted at the entry: 1 of 1 inserted; not fitted: 0 of 2." in text


def test_an_episode_that_never_nears_the_rim_has_no_entry_and_other_recordings_are_refused(tmp_path):
    from bvcf.entry import episode_entry

    path = _recording(tmp_path, 1)
    from bvcf.data.recording import load_recording

    recording = load_recording(path)
    for body in recording.objects:
        if body.name == "peg":
            body.poses[:, 2] += 0.1  # 10 cm higher all along
    assert episode_entry(recording)["step"] is None
    recording.objects = [body for body in recording.objects if body.name != "peg"]
    with pytest.raises(ValueError, match="UR5ePegInsertion-v1 recordings"):
        episode_entry(recording)
    with pytest.raises(FileNotFoundError, match="no recordings"):
        main(EntryConfig(folders=(tmp_path / "empty",)))
