"""``python -m bvcf.sweep``: each disturbance knob alone, its csv and figure."""

import csv

import pytest

from bvcf.sweep import SweepConfig, knob_disturbance, sweep
from bvcf.tasks.disturbances import PRESETS


def test_a_knob_at_scale_one_is_strongs_setting_of_it_and_leaves_every_other_knob_off():
    occlusion = knob_disturbance("occlusion", 1.0)
    assert occlusion.occlusion_prob == PRESETS["strong"].occlusion_prob
    assert occlusion.rgb_noise_std == 0 and occlusion.action_delay_steps == 0
    assert knob_disturbance("occlusion", 2.0).occlusion_prob == 1.0  # a probability stays one
    assert knob_disturbance("delay", 1.5).action_delay_steps == 3
    assert knob_disturbance("push", 0.5).push_rate_hz == PRESETS["strong"].push_rate_hz
    assert knob_disturbance("push", 0.0) == PRESETS["none"]
    with pytest.raises(ValueError, match="valid: sensor_noise"):
        knob_disturbance("wind", 1.0)


def test_the_parts_of_the_light_each_alone_make_up_the_light_knob():
    strong = PRESETS["strong"]
    color = knob_disturbance("light_color", 1.0)
    assert color.light_color_jitter == strong.light_color_jitter
    assert color.light_intensity_range == 0 and color.light_direction_jitter_deg == 0
    assert color.light_change_period_s == strong.light_change_period_s  # it drifts as strong's light does
    parts = [knob_disturbance(f"light_{part}", 1.0) for part in ("intensity", "color", "direction")]
    whole = knob_disturbance("light", 1.0)
    for name in ("light_intensity_range", "light_color_jitter", "light_direction_jitter_deg"):
        assert sum(getattr(part, name) for part in parts) == getattr(whole, name)
    assert "light_color" not in SweepConfig().knobs  # a sweep runs the light as one unless told


def test_the_calibration_errors_parts_each_alone_make_up_the_calibration_knob():
    turned, moved = knob_disturbance("calibration_rotation", 1.0), knob_disturbance("calibration_position", 1.0)
    strong = PRESETS["strong"]
    assert (turned.camera_rotation_jitter_deg, turned.camera_position_jitter_mm) == \
        (strong.camera_rotation_jitter_deg, 0)
    assert (moved.camera_rotation_jitter_deg, moved.camera_position_jitter_mm) == \
        (0, strong.camera_position_jitter_mm)
    whole = knob_disturbance("calibration", 1.0)
    assert (whole.camera_rotation_jitter_deg, whole.camera_position_jitter_mm) == \
        (turned.camera_rotation_jitter_deg, moved.camera_position_jitter_mm)
    assert "calibration_rotation" not in SweepConfig().knobs


@pytest.mark.parametrize("whole, parts", [("sensor_noise", ("sensor_rgb", "sensor_depth", "sensor_ft")),
                                         ("light", ("light_intensity", "light_color", "light_direction")),
                                         ("calibration", ("calibration_rotation", "calibration_position"))])
def test_each_field_of_a_knob_is_in_exactly_one_of_its_parts_which_set_strongs_value_alone(whole, parts):
    from dataclasses import fields

    strong, off = PRESETS["strong"], PRESETS["none"]
    whole_setting = knob_disturbance(whole, 1.0)
    changed = {part: {f.name for f in fields(off) if getattr(knob_disturbance(part, 1.0), f.name) != getattr(off, f.name)}
               for part in parts}
    held = {"light_change_period_s"}  # a period, on whenever a light part is
    in_whole = {f.name for f in fields(off) if getattr(whole_setting, f.name) != getattr(off, f.name)} - held
    assert sorted(name for names in changed.values() for name in names - held) == sorted(in_whole)
    for part, names in changed.items():
        assert names - held, f"{part} changes nothing"
        for name in names:
            assert getattr(knob_disturbance(part, 1.0), name) == getattr(strong, name)
    assert not set(parts) & set(SweepConfig().knobs)  # a sweep runs the whole knob unless told


def test_the_sweep_on_two_seeds_and_two_points_writes_its_csv_and_figure(tmp_path):
    config = SweepConfig(methods=("expert",), knobs=("delay",), scales=(0.0, 2.0), trials=2, seed_start=90000,
                         out=tmp_path)
    rows = sweep(config)
    assert [(r["knob"], r["scale"], r["trials"]) for r in rows] == [("delay", 0.0, 2), ("delay", 2.0, 2)]
    with open(tmp_path / "UR5eGrasp-v1.csv") as f:
        table = list(csv.DictReader(f))
    assert [float(r["scale"]) for r in table] == [0.0, 2.0]
    assert '"action_delay_steps": 4' in table[1]["values"]
    assert (tmp_path / "UR5eGrasp-v1.png").stat().st_size > 10_000
    assert "| expert | delay | 2 |" in (tmp_path / "README.md").read_text()
    assert sweep(config) == rows  # finished cells are not run again


def test_every_knob_off_is_one_cell_run_once(tmp_path):
    config = SweepConfig(methods=("expert",), knobs=("delay", "push"), scales=(0.0,), trials=1, seed_start=90000,
                         out=tmp_path)
    rows = sweep(config)
    assert [r["knob"] for r in rows] == ["delay", "push"] and rows[0]["successes"] == rows[1]["successes"]
    assert len(list((tmp_path / "trials").glob("*.jsonl"))) == 1
    assert "push_force_n" in rows[1]["values"] and "push_force_n" not in rows[0]["values"]
