"""The disturbance config: presets, overrides, validation, and the knobs applied so far."""

import gymnasium as gym
import pytest
import torch

import bvcf  # noqa: F401
from bvcf.tasks.disturbances import PRESETS, DisturbanceConfig, perturb_depth, resolve_disturbance


def test_presets_grow_in_strength():
    none, moderate, strong = (PRESETS[k] for k in ("none", "moderate", "strong"))
    assert none == DisturbanceConfig()
    for field in ("rgb_noise_std", "depth_dropout_prob", "push_force_n", "action_delay_steps"):
        assert getattr(none, field) <= getattr(moderate, field) < getattr(strong, field)


def test_overrides_and_bad_values():
    config = resolve_disturbance("strong", rgb_noise_std=1.5)
    assert config.rgb_noise_std == 1.5 and config.push_force_n == PRESETS["strong"].push_force_n
    with pytest.raises(ValueError, match=r"rgb_noise_std.*\[0.0, inf\), finite"):
        DisturbanceConfig(rgb_noise_std=-1)
    with pytest.raises(ValueError, match=r"depth_dropout_prob.*\[0.0, 1.0\]"):
        DisturbanceConfig(depth_dropout_prob=1.5)
    with pytest.raises(ValueError, match="valid: none, moderate, strong"):
        resolve_disturbance("hurricane")
    with pytest.raises(ValueError, match="unknown disturbance fields"):
        resolve_disturbance("none", wind=3)


def test_depth_noise_grows_with_distance_squared():
    gen = torch.Generator().manual_seed(0)
    near = torch.full((20000,), 500, dtype=torch.int16)
    far = torch.full((20000,), 1500, dtype=torch.int16)
    std_near = (perturb_depth(near, 0.0042, 0.0, gen).float() - 500).std()
    std_far = (perturb_depth(far, 0.0042, 0.0, gen).float() - 1500).std()
    assert float(std_far / std_near) == pytest.approx(9.0, rel=0.15)
    dropped = perturb_depth(near, 0.0, 0.1, gen)
    assert float((dropped == 0).float().mean()) == pytest.approx(0.1, abs=0.01)


def test_rgb_noise_is_reproducible_from_the_seed():
    env = gym.make("UR5eTable-v1", obs_mode="rgbd", camera_width=32, camera_height=32, rgb_noise_std=10.0)
    clean = gym.make("UR5eTable-v1", obs_mode="rgbd", camera_width=32, camera_height=32)
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    c, _ = clean.reset(seed=5)
    rgb = lambda o: o["sensor_data"]["scene_camera"]["rgb"].float()
    torch.testing.assert_close(rgb(a), rgb(b))
    assert float((rgb(a) - rgb(c)).std()) == pytest.approx(10.0, rel=0.2)
    env.close(), clean.close()


def test_action_delay_shifts_the_executed_action():
    delayed = gym.make("UR5eTable-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", action_delay_steps=2)
    prompt = gym.make("UR5eTable-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    heights = {}
    for name, env in (("delayed", delayed), ("prompt", prompt)):
        env.reset(seed=0)
        start = float(env.unwrapped.agent.tcp_pose.p[0, 2])
        lift = torch.tensor([[0, 0, 0.2, 0, 0, 0, 1.0]])
        heights[name] = []
        for _ in range(3):
            env.step(lift)
            heights[name].append(float(env.unwrapped.agent.tcp_pose.p[0, 2]) - start)
        env.close()
    assert heights["prompt"][0] > 0.015
    assert abs(heights["delayed"][0]) < 1e-3 and abs(heights["delayed"][1]) < 1e-3
    assert heights["delayed"][2] == pytest.approx(heights["prompt"][0], abs=2e-3)


def _table(**knobs):
    return gym.make("UR5eTable-v1", obs_mode="rgbd", camera_width=48, camera_height=48, **knobs)


def _scene(obs, key="rgb"):
    return obs["sensor_data"]["scene_camera"][key].float()


def test_lighting_changes_between_and_within_episodes():
    lit, clean = _table(light_intensity_range=0.9, light_change_period_s=1.0), _table()
    brightness = {"lit": [], "clean": []}
    for name, env in (("lit", lit), ("clean", clean)):
        for seed in range(4):
            obs, _ = env.reset(seed=seed)
            brightness[name].append(float(_scene(obs).mean()))
    assert torch.tensor(brightness["clean"]).std() < 0.5
    assert torch.tensor(brightness["lit"]).std() > 5.0
    lit.reset(seed=0)
    within = [float(_scene(lit.step(lit.unwrapped.hold_action())[0]).mean()) for _ in range(10)]
    assert max(within) - min(within) > 5.0
    lit.close(), clean.close()


def test_the_light_and_the_occluder_move_wherever_something_renders_and_are_left_alone_where_nothing_does():
    """The lighting and the occluder (no collision shape) are set only where they can be seen: with camera
    observations or a render mode. When the occluder is in the line of sight (the event) is the same in all."""
    knobs = dict(light_intensity_range=0.9, light_change_period_s=1.0, occlusion_prob=1.0, occluder_size=0.1)
    colours, places, events = {}, {}, {}
    for name, kwargs in (("rgbd", dict(obs_mode="rgbd", camera_width=32, camera_height=32)),
                         ("state, rendered", dict(obs_mode="state", render_mode="rgb_array")),
                         ("state", dict(obs_mode="state"))):
        env = gym.make("UR5eTable-v1", **kwargs, **knobs)
        env.reset(seed=1)
        scene = env.unwrapped.disturbances.scene
        light = scene.lights[0][0]
        seen, where, occluded = [], [], []
        for _ in range(12):
            env.step(env.unwrapped.hold_action())
            seen.append(tuple(light.color))
            where.append(tuple(scene.occluder.pose.p[0].tolist()))
            occluded.append(bool(scene.occluded[0]))
        colours[name], places[name], events[name] = len(set(seen)), len(set(where)), occluded
        env.close()
    assert colours["rgbd"] > 1 and colours["state, rendered"] > 1 and places["rgbd"] > 1 and places["state, rendered"] > 1
    assert colours["state"] == 1 and places["state"] == 1
    assert events["rgbd"] == events["state, rendered"] == events["state"] and any(events["state"])


def test_occluder_hides_part_of_the_scene_camera_view():
    occluded, clean = _table(occlusion_prob=1.0, occluder_size=0.1), _table()
    hidden = []
    for name, env in (("occluded", occluded), ("clean", clean)):
        env.reset(seed=3)
        depths = [_scene(env.step(env.unwrapped.hold_action())[0], "depth") for _ in range(30)]
        hidden.append(depths)
    changed = [float(((a - b).abs() > 50).float().mean()) for a, b in zip(*hidden)]
    assert max(changed) > 0.02  # the occluder sits in front of the table for part of the sweep
    assert min(changed) < max(changed)  # and it moves
    occluded.close(), clean.close()


def test_camera_jitter_moves_the_camera_but_reports_the_calibrated_pose():
    jittered, clean = _table(camera_position_jitter_mm=10.0, camera_rotation_jitter_deg=2.0), _table()
    a, _ = jittered.reset(seed=2)
    b, _ = clean.reset(seed=2)
    for uid in ("scene_camera", "wrist_camera"):
        for key in ("extrinsic_cv", "cam2world_gl", "intrinsic_cv"):
            torch.testing.assert_close(a["sensor_param"][uid][key], b["sensor_param"][uid][key], atol=1e-4, rtol=0)
        assert float((a["sensor_data"][uid]["depth"].float() - b["sensor_data"][uid]["depth"].float()).abs().mean()) > 1.0
    jittered.close(), clean.close()


def test_pushes_change_object_velocity_and_arm_position():
    def run(**knobs):
        env = gym.make("UR5eGrasp-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", **knobs)
        env.reset(seed=4)
        env.step(env.unwrapped.hold_action())
        u = env.unwrapped
        result = float(u.obj.get_linear_velocity()[0, :2].norm()), u.agent.tcp_pose.p[0].clone()
        env.close()
        return result

    calm_speed, calm_tcp = run()
    kicked_speed, _ = run(push_rate_hz=1000.0, push_object_speed=0.3)
    _, pushed_tcp = run(push_rate_hz=1000.0, push_force_n=300.0)
    assert calm_speed < 0.01 and kicked_speed > 0.05
    assert float((pushed_tcp - calm_tcp)[:2].norm()) > 5e-4
