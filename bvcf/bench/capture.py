"""The capture section: a 128 x 128 RGB-D capture of our scene next to a bare SAPIEN scene and PickCube-v1."""

from __future__ import annotations

from typing import Callable

import gymnasium as gym
import sapien
from mani_skill.render.shaders import PREBUILT_SHADER_CONFIGS, set_shader_pack
from mani_skill.utils import sapien_utils

import bvcf  # noqa: F401
from bvcf.tasks.base import SCENE_CAMERA_EYE, SCENE_CAMERA_FOVY, SCENE_CAMERA_TARGET, SCENE_CAMERA_UID

from .timing import median_seconds


def bare_sapien_capture(resolution: int) -> Callable[[], object]:
    """A scene with one lit box and one camera (our scene camera's pose and
    intrinsics), with ManiSkill's default
    ("minimal") shader and picture formats: the floor of what a capture costs."""
    set_shader_pack(PREBUILT_SHADER_CONFIGS["minimal"])
    scene = sapien.Scene()
    scene.set_ambient_light([0.4, 0.4, 0.4])
    scene.add_directional_light([0.3, 0.5, -1.0], [0.9, 0.9, 0.9])
    builder = scene.create_actor_builder()
    builder.add_box_visual(half_size=[0.1, 0.1, 0.1])
    builder.build_static()
    camera = scene.add_camera("camera", resolution, resolution, SCENE_CAMERA_FOVY, 0.01, 4.0)
    camera.set_entity_pose(sapien_utils.look_at(SCENE_CAMERA_EYE, SCENE_CAMERA_TARGET).sp)

    def capture():
        scene.update_render()
        camera.take_picture()
        return camera.get_picture("Color"), camera.get_picture("PositionSegmentation")

    return capture


def maniskill_capture(env_id: str, camera_uid: str, resolution: int, **kwargs) -> tuple[Callable[[], object], gym.Env]:
    env = gym.make(env_id, obs_mode="rgbd", **kwargs)
    env.reset(seed=0)
    unwrapped = env.unwrapped
    camera = unwrapped._sensors[camera_uid]

    def capture():
        unwrapped.scene.update_render()
        camera.capture()
        return camera.get_obs(rgb=True, depth=True)

    return capture, env


def bench_capture(resolution: int = 128, repeats: int = 100) -> dict[str, float]:
    bare = median_seconds(bare_sapien_capture(resolution), repeats)
    ur5e_fn, ur5e_env = maniskill_capture("UR5eTable-v1", SCENE_CAMERA_UID, resolution,
                                          camera_width=resolution, camera_height=resolution)
    ur5e = median_seconds(ur5e_fn, repeats)
    ur5e_env.close()
    panda_fn, panda_env = maniskill_capture("PickCube-v1", "base_camera", resolution,
                                            sensor_configs=dict(width=resolution, height=resolution))
    panda = median_seconds(panda_fn, repeats)
    panda_env.close()
    print(f"\n== capture: one {resolution}x{resolution} RGB-D frame, median of {repeats} ==")
    print(f"{'scene':<34}{'ms/frame':>10}{'x bare':>9}")
    for name, value in (("bare SAPIEN scene (1 box)", bare), ("UR5e on table (UR5eTable-v1)", ur5e),
                        ("Panda, ManiSkill PickCube-v1", panda)):
        print(f"{name:<34}{value * 1e3:>10.2f}{value / bare:>9.1f}")
    print(f"target: UR5e / bare <= 2  ->  measured {ur5e / bare:.2f}")
    return dict(bare_s=bare, ur5e_s=ur5e, panda_s=panda, ur5e_ratio=ur5e / bare, panda_ratio=panda / bare)
