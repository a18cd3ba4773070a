"""The one-object tabletop scene: graspable shapes, and ``TabletopObjectEnv``, which the grasp and dynamic-operation
tasks build on."""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import sapien
import torch
import trimesh

from mani_skill.utils.structs import Actor
from mani_skill.utils.structs.pose import Pose

from bvcf.agents.ur5e.urdf import cache_folder

from .base import UR5eTableEnv

OBJECT_DENSITY = 600.0  # kg/m^3, light wood
OBJECT_ANGULAR_DAMPING = 2.0  # 1/s
WORKSPACE_CENTER = (-0.1, 0.0)  # x, y of the region objects appear in
WORKSPACE_HALF = (0.08, 0.12)


@dataclass(frozen=True)
class GraspObject:
    """One graspable shape. ``half_height`` is the resting height of its centre;
    ``grasp_width`` the width the jaws close across along the object's y axis; ``yaw_period`` the turn about
    the vertical that gives the same grasp (pi/2 for a cube, pi for a bar, 0 for a body of revolution, which
    any yaw grasps alike)."""

    name: str
    kind: str  # box | cylinder | sphere | mesh
    size: tuple[float, ...]
    half_height: float
    grasp_width: float
    rgb: tuple[float, float, float]
    yaw_period: float


def _hex_prism() -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=0.024, height=0.06, sections=6)


def _lying_capsule() -> trimesh.Trimesh:
    capsule = trimesh.creation.capsule(height=0.07, radius=0.018, count=[8, 8])
    return capsule.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))


MESH_SHAPES = {"hex_prism": _hex_prism, "capsule": _lying_capsule}

OBJECTS: tuple[GraspObject, ...] = (
    GraspObject("cube_small", "box", (0.018, 0.018, 0.018), 0.018, 0.036, (0.85, 0.25, 0.2), math.pi / 2),
    GraspObject("cube_large", "box", (0.028, 0.028, 0.028), 0.028, 0.056, (0.2, 0.55, 0.85), math.pi / 2),
    GraspObject("bar", "box", (0.05, 0.016, 0.022), 0.022, 0.032, (0.95, 0.7, 0.15), math.pi),
    GraspObject("cylinder", "cylinder", (0.022, 0.04), 0.04, 0.044, (0.3, 0.75, 0.35), 0.0),
    GraspObject("sphere", "sphere", (0.024,), 0.024, 0.048, (0.75, 0.35, 0.8), 0.0),
    # trimesh's hexagon has corners on x: the jaws close across two flats along y, and again every 60 degrees
    GraspObject("hex_prism", "mesh", (), 0.03, 0.0416, (0.9, 0.5, 0.3), math.pi / 3),
    GraspObject("capsule", "mesh", (), 0.018, 0.036, (0.35, 0.8, 0.8), math.pi),
)


def _mesh_file(name: str) -> str:
    mesh = MESH_SHAPES[name]()
    data = mesh.export(file_type="obj")
    digest = hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()[:12]
    folder = cache_folder() / "objects"
    path = folder / f"{name}-{digest}.obj"
    if not path.exists():
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(data if isinstance(data, str) else data.decode())
        os.replace(tmp, path)
    return str(path)


def build_grasp_object(scene, spec: GraspObject, name: str, scene_idxs=None) -> Actor:
    builder = scene.create_actor_builder()
    material = sapien.render.RenderMaterial(base_color=[*spec.rgb, 1.0])
    if spec.kind == "box":
        builder.add_box_collision(half_size=spec.size, density=OBJECT_DENSITY)
        builder.add_box_visual(half_size=spec.size, material=material)
    elif spec.kind == "cylinder":
        upright = sapien.Pose(q=[math.cos(math.pi / 4), 0, -math.sin(math.pi / 4), 0])  # SAPIEN cylinders lie along x
        builder.add_cylinder_collision(pose=upright, radius=spec.size[0], half_length=spec.size[1], density=OBJECT_DENSITY)
        builder.add_cylinder_visual(pose=upright, radius=spec.size[0], half_length=spec.size[1], material=material)
    elif spec.kind == "sphere":
        builder.add_sphere_collision(radius=spec.size[0], density=OBJECT_DENSITY)
        builder.add_sphere_visual(radius=spec.size[0], material=material)
    else:
        path = _mesh_file(spec.name)
        builder.add_convex_collision_from_file(path, density=OBJECT_DENSITY)
        builder.add_visual_from_file(path, material=material)
    builder.initial_pose = sapien.Pose(p=[0, 0, spec.half_height])
    if scene_idxs is not None:
        builder.set_scene_idxs(scene_idxs)
    actor = builder.build(name=name)
    for body in actor._bodies:
        # Two pads pinch a sphere or a lying capsule at points, about which PhysX
        # lets it spin freely; real pads' contact patches resist that.
        body.set_angular_damping(OBJECT_ANGULAR_DAMPING)
    return actor


APPROACH_HEIGHT = 0.10  # m, pre-grasp height above the grasp point
GRASP_MIN_HEIGHT = 0.012  # m, lowest TCP height of a grasp: the fingertips stay off the table


class TabletopObjectEnv(UR5eTableEnv):
    """A table scene with one object per environment, drawn from ``object_pool``
    at each reconfiguration (every episode when ``num_envs == 1``, as
    ManiSkill's PickSingleYCB-v1 does). The object is ``self.obj``, the target
    of object pushes."""

    object_pool: tuple[GraspObject, ...] = OBJECTS
    visual_target_actor = "object"
    hold_lift = 0.12  # clear of the table and of the resting objects, as the experts lift

    def __init__(self, *args, reconfiguration_freq=None, num_envs: int = 1, objects: Optional[Sequence[str]] = None,
                 pose_scale: float = 1.0, **kwargs):
        """``objects``: names from ``object_pool`` to draw from (default: all); ``pose_scale`` in [0, 1]
        scales the position range and the yaw range of the object's placement (0: the centre, yaw 0)."""
        if objects is not None:
            names = [o.name for o in self.object_pool]
            unknown = [name for name in objects if name not in names]
            if unknown or not objects:
                raise ValueError(f"objects: unknown or none {unknown or list(objects)}; valid: {', '.join(names)}")
            self.object_pool = tuple(o for o in self.object_pool if o.name in objects)
        if not 0.0 <= pose_scale <= 1.0:
            raise ValueError(f"pose_scale must be in [0, 1], got {pose_scale!r}")
        self.pose_scale = float(pose_scale)
        if reconfiguration_freq is None:
            reconfiguration_freq = 1 if num_envs == 1 else 0
        super().__init__(*args, reconfiguration_freq=reconfiguration_freq, num_envs=num_envs, **kwargs)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        choice = self._batched_episode_rng.choice(len(self.object_pool), replace=True)
        self.object_specs = [self.object_pool[int(i)] for i in np.atleast_1d(choice)]
        parts = []
        for i, spec in enumerate(self.object_specs):
            parts.append(build_grasp_object(self.scene, spec, f"{spec.name}-{i}", scene_idxs=[i]))
            self.remove_from_state_dict_registry(parts[-1])
        self.obj = Actor.merge(parts, name="object")
        self.add_to_state_dict_registry(self.obj)
        self.disturbed_object = self.obj
        self.object_half_heights = torch.tensor([s.half_height for s in self.object_specs], device=self.device)
        self.object_yaw_periods = torch.tensor([s.yaw_period for s in self.object_specs], device=self.device)

    def place_object(self, env_idx: torch.Tensor, xy: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Set the objects of ``env_idx`` resting on the table at xy with orientation q; returns their centres."""
        xyz = torch.cat([xy, self.object_half_heights[env_idx, None]], dim=1)
        self.obj.set_pose(Pose.create_from_pq(p=xyz, q=q))
        return xyz
