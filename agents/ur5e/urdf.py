"""Builds the UR5e + parallel-gripper URDF from :mod:`.constants`.

Each arm link's frame is the DH frame of the previous joint turned by its own
joint angle, so joint ``i`` sits at the origin of link ``i`` with axis ``z`` and
the fixed part ``Tz(d) Tx(a) Rx(alpha)`` of DH row ``i`` is the origin of joint
``i + 1``. The URDF's kinematics are therefore exactly the DH kinematics.

Visuals and collisions are primitives (cylinders and boxes) so that software
rendering stays cheap; inertias are those of a solid cylinder of each link's
size and are approximate (Universal Robots publishes masses and centres of
mass, not inertia tensors).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from . import constants as C

SILVER = (0.78, 0.80, 0.82, 1.0)
UR_BLUE = (0.36, 0.60, 0.84, 1.0)
DARK = (0.18, 0.18, 0.20, 1.0)
BLACK = (0.06, 0.06, 0.07, 1.0)
PAD = (0.55, 0.12, 0.10, 1.0)

Y_AXIS = (math.pi / 2, 0.0, 0.0)  # rpy turning a URDF cylinder (local z) onto y
X_AXIS = (0.0, math.pi / 2, 0.0)  # ... onto x
Z_AXIS = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Shape:
    """One primitive, used as visual and collision: ``cylinder`` size=(r, h) or ``box`` size=(x, y, z)."""

    kind: str
    size: tuple[float, ...]
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = Z_AXIS
    rgba: tuple[float, float, float, float] = SILVER


def _fixed_dh_part(row: C.DHRow) -> np.ndarray:
    """The joint-independent part Tz(d) Tx(a) Rx(alpha) of one DH row."""
    ca, sa = math.cos(row.alpha), math.sin(row.alpha)
    return np.array(
        [[1, 0, 0, row.a], [0, ca, -sa, 0], [0, sa, ca, row.d], [0, 0, 0, 1]], dtype=np.float64
    )


def _arm_shapes() -> list[list[Shape]]:
    """Primitives per arm link (base .. wrist 3), in each link's own frame."""
    d1, a2, a3 = C.DH[0].d, C.DH[1].a, C.DH[2].a
    d4, d5, d6 = C.DH[3].d, C.DH[4].d, C.DH[5].d
    shoulder_offset = 0.138  # the upper arm sits this far along the shoulder axis
    forearm_offset = 0.007
    return [
        [Shape("cylinder", (0.075, 0.09), (0, 0, 0.045), rgba=SILVER)],
        [Shape("cylinder", (0.06, 0.13), (0, 0, 0.09 + 0.065), rgba=UR_BLUE)],
        [
            Shape("cylinder", (0.06, 0.13), (0, 0, shoulder_offset - 0.005), rgba=UR_BLUE),
            Shape("cylinder", (0.045, abs(a2) - 0.11), (a2 / 2, 0, shoulder_offset), X_AXIS, SILVER),
            Shape("cylinder", (0.055, 0.11), (a2, 0, shoulder_offset), rgba=UR_BLUE),
        ],
        [
            Shape("cylinder", (0.05, 0.10), (0, 0, 0.04), rgba=UR_BLUE),
            Shape("cylinder", (0.038, abs(a3) - 0.09), (a3 / 2, 0, forearm_offset), X_AXIS, SILVER),
        ],
        [Shape("cylinder", (0.045, 0.10), (0, 0, d4 - 0.02), rgba=UR_BLUE)],
        [Shape("cylinder", (0.045, 0.10), (0, 0, d5 - 0.03), rgba=UR_BLUE)],
        [
            Shape("cylinder", (0.045, 0.075), (0, 0, d6 - 0.0475), rgba=UR_BLUE),
            Shape("cylinder", (0.032, 0.01), (0, 0, d6 - 0.005), rgba=DARK),
        ],
    ]


def _camera_mount_rpy(tilt_deg: float = 8.0) -> tuple[float, float, float]:
    """Orientation of the wrist camera: SAPIEN cameras look along their +x; this
    points +x along the tool axis, tilted towards it from a mount on the -x side."""
    tilt = math.radians(tilt_deg)
    forward = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    left = np.array([0.0, 1.0, 0.0])
    up = np.cross(forward, left)
    matrix = np.stack([forward, left, up], axis=1)
    return tuple(float(v) for v in Rotation.from_matrix(matrix).as_euler("xyz"))


CAMERA_MOUNT_XYZ = (-0.075, 0.0, 0.07)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in values)


def _cylinder_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    side = mass * (3 * radius**2 + length**2) / 12
    return side, side, mass * radius**2 / 2


MESH_SECTIONS = 16  # facets around a cylinder: cheap to rasterise in software, still round


def _primitive_mesh(shape: Shape) -> trimesh.Trimesh:
    if shape.kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=shape.size[0], height=shape.size[1], sections=MESH_SECTIONS)
    else:
        mesh = trimesh.creation.box(extents=shape.size)
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler("xyz", shape.rpy).as_matrix()
    transform[:3, 3] = shape.xyz
    return mesh.apply_transform(transform)


class _Builder:
    """URDF writer. Visuals of one link and one colour are merged into one
    low-poly mesh (one draw call each); collisions stay exact primitives."""

    def __init__(self, name: str):
        self.robot = ET.Element("robot", name=name)
        self.meshes: dict[str, trimesh.Trimesh] = {}

    def link(self, name: str, mass: float, com, inertia_diag, shapes: list[Shape], collide: bool = True):
        link = ET.SubElement(self.robot, "link", name=name)
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "origin", xyz=_fmt(com), rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=f"{mass:.10g}")
        ixx, iyy, izz = inertia_diag
        ET.SubElement(inertial, "inertia", ixx=f"{ixx:.6g}", iyy=f"{iyy:.6g}", izz=f"{izz:.6g}", ixy="0", ixz="0", iyz="0")
        for colour in dict.fromkeys(s.rgba for s in shapes):
            mesh_name = f"{name}_{len(self.meshes)}.obj"
            self.meshes[mesh_name] = trimesh.util.concatenate([_primitive_mesh(s) for s in shapes if s.rgba == colour])
            visual = ET.SubElement(link, "visual")
            ET.SubElement(visual, "origin", xyz="0 0 0", rpy="0 0 0")
            ET.SubElement(ET.SubElement(visual, "geometry"), "mesh", filename=f"{MESH_FOLDER}/{mesh_name}")
            material = ET.SubElement(visual, "material", name=f"{name}_{len(self.meshes)}")
            ET.SubElement(material, "color", rgba=_fmt(colour))
        for shape in shapes if collide else ():
            element = ET.SubElement(link, "collision")
            ET.SubElement(element, "origin", xyz=_fmt(shape.xyz), rpy=_fmt(shape.rpy))
            geometry = ET.SubElement(element, "geometry")
            if shape.kind == "cylinder":
                ET.SubElement(geometry, "cylinder", radius=f"{shape.size[0]:.6g}", length=f"{shape.size[1]:.6g}")
            else:
                ET.SubElement(geometry, "box", size=_fmt(shape.size))
        return link

    def joint(self, name: str, kind: str, parent: str, child: str, xyz=(0, 0, 0), rpy=(0, 0, 0),
              axis=None, limit=None):
        joint = ET.SubElement(self.robot, "joint", name=name, type=kind)
        ET.SubElement(joint, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=child)
        if axis is not None:
            ET.SubElement(joint, "axis", xyz=_fmt(axis))
        if limit is not None:
            lower, upper, effort, velocity = limit
            ET.SubElement(joint, "limit", lower=f"{lower:.10g}", upper=f"{upper:.10g}",
                          effort=f"{effort:.10g}", velocity=f"{velocity:.10g}")
        return joint

    def tostring(self) -> str:
        ET.indent(self.robot)
        return ET.tostring(self.robot, encoding="unicode")


def build_urdf() -> str:
    """The URDF text of the UR5e with the gripper, TCP, wrist camera mount and flange F/T frame."""
    return _build().tostring()


def _build() -> _Builder:
    b = _Builder("ur5e")
    shapes = _arm_shapes()
    b.link(C.ARM_LINK_NAMES[0], C.BASE_MASS, (0, 0, 0.045), _cylinder_inertia(C.BASE_MASS, 0.075, 0.09), shapes[0])
    previous_fixed = np.eye(4)
    for i, joint_name in enumerate(C.ARM_JOINT_NAMES):
        parent, child = C.ARM_LINK_NAMES[i], C.ARM_LINK_NAMES[i + 1]
        fixed = _fixed_dh_part(C.DH[i])
        # centre of mass: published in DH frame i, i.e. after the fixed part of row i
        com = (fixed @ np.array([*C.LINK_COMS[i], 1.0]))[:3]
        main = max(shapes[i + 1], key=lambda s: s.size[0] * s.size[-1])
        inertia = _cylinder_inertia(C.LINK_MASSES[i], main.size[0], main.size[-1])
        b.link(child, C.LINK_MASSES[i], com, inertia, shapes[i + 1])
        lower, upper = C.JOINT_POSITION_LIMITS[i]
        b.joint(
            joint_name, "revolute", parent, child,
            xyz=previous_fixed[:3, 3], rpy=Rotation.from_matrix(previous_fixed[:3, :3]).as_euler("xyz"),
            axis=(0, 0, 1), limit=(lower, upper, C.JOINT_TORQUE_LIMITS[i], C.JOINT_VELOCITY_LIMITS[i]),
        )
        previous_fixed = fixed
    _add_gripper(b, flange_origin=previous_fixed)
    return b


def _add_gripper(b: _Builder, flange_origin: np.ndarray) -> None:
    housing = C.GRIPPER_HOUSING_LENGTH
    b.link(
        C.FLANGE_LINK, C.GRIPPER_HOUSING_MASS, (0, 0, housing / 2),
        _cylinder_inertia(C.GRIPPER_HOUSING_MASS, 0.045, housing),
        [
            Shape("cylinder", (0.038, 0.02), (0, 0, 0.01), rgba=DARK),
            Shape("box", (0.06, 0.095, housing - 0.02), (0, 0, 0.02 + (housing - 0.02) / 2), rgba=BLACK),
        ],
    )
    b.joint("flange_joint", "fixed", C.ARM_LINK_NAMES[-1], C.FLANGE_LINK,
            xyz=flange_origin[:3, 3], rpy=Rotation.from_matrix(flange_origin[:3, :3]).as_euler("xyz"))
    length, pad_len, pad_t = C.GRIPPER_FINGER_LENGTH, C.GRIPPER_PAD_LENGTH, C.GRIPPER_PAD_THICKNESS
    bar_t = 0.010
    for side, sign in (("left", 1.0), ("right", -1.0)):
        name = f"{side}_finger"
        b.link(
            name, C.GRIPPER_FINGER_MASS, (0, sign * (pad_t + bar_t / 2), length / 2),
            _cylinder_inertia(C.GRIPPER_FINGER_MASS, 0.012, length),
            [
                Shape("box", (0.022, bar_t, length), (0, sign * (pad_t + bar_t / 2), length / 2), rgba=DARK),
                Shape("box", (0.022, pad_t, pad_len), (0, sign * pad_t / 2, length - pad_len / 2), rgba=PAD),
            ],
        )
        b.joint(f"{name}_joint", "prismatic", C.FLANGE_LINK, name, xyz=(0, 0, housing), axis=(0, sign, 0),
                limit=(0.0, C.GRIPPER_FINGER_TRAVEL, C.GRIPPER_MAX_FORCE / 2, C.GRIPPER_FINGER_SPEED))
    b.link(C.TCP_LINK, 1e-3, (0, 0, 0), (1e-7, 1e-7, 1e-7), [], collide=False)
    b.joint("tcp_joint", "fixed", C.FLANGE_LINK, C.TCP_LINK, xyz=(0, 0, C.TCP_OFFSET))
    b.link(C.CAMERA_LINK, C.CAMERA_MASS, (0, 0, 0), (1e-5, 1e-5, 1e-5),
           [Shape("box", (0.025, 0.09, 0.025), (0, 0, 0), rgba=DARK)], collide=False)
    b.joint("camera_joint", "fixed", C.FLANGE_LINK, C.CAMERA_LINK, xyz=CAMERA_MOUNT_XYZ, rpy=_camera_mount_rpy())


MESH_FOLDER = "meshes"


def cache_folder() -> Path:
    """Where built assets (URDF, meshes) are written: ``$XDG_CACHE_HOME/bvcf``."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "bvcf"


@functools.lru_cache(maxsize=None)
def urdf_path() -> str:
    """Path of the built URDF and its meshes, written once per content into the user's cache folder."""
    builder = _build()
    text = builder.tostring()
    digest = hashlib.sha256(text.encode() + MESH_SECTIONS.to_bytes(2, "little")).hexdigest()[:16]
    folder = cache_folder() / f"ur5e-{digest}"
    path = folder / "ur5e.urdf"
    if not path.exists():
        # Built in a temporary folder and renamed: parallel envs may build at once.
        tmp = folder.with_name(f"{folder.name}.{os.getpid()}.tmp")
        (tmp / MESH_FOLDER).mkdir(parents=True, exist_ok=True)
        for name, mesh in builder.meshes.items():
            mesh.export(tmp / MESH_FOLDER / name)
        (tmp / "ur5e.urdf").write_text(text)
        try:
            os.rename(tmp, folder)
        except OSError:  # another process won the race
            shutil.rmtree(tmp, ignore_errors=True)
    return str(path)
