"""The UR5e URDF against its constants: kinematics, limits, masses, packaging."""

import math
import re
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sapien
import torch

from bvcf.agents.ur5e import constants as C
from bvcf.agents.ur5e.kinematics import forward_kinematics
from bvcf.agents.ur5e.urdf import build_urdf, urdf_path

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def articulation():
    scene = sapien.Scene()
    loader = scene.create_urdf_loader()
    loader.fix_root_link = True
    robot = loader.load(urdf_path())
    yield robot


def _joint_order(robot):
    return [j.name for j in robot.get_active_joints()]


def test_urdf_forward_kinematics_matches_dh(articulation):
    rng = np.random.default_rng(0)
    names = _joint_order(articulation)
    arm_idx = [names.index(n) for n in C.ARM_JOINT_NAMES]
    flange = next(l for l in articulation.get_links() if l.name == C.FLANGE_LINK)
    base = next(l for l in articulation.get_links() if l.name == "base_link")
    worst = 0.0
    for _ in range(128):
        q_arm = rng.uniform(-math.pi, math.pi, size=6)
        qpos = np.zeros(articulation.dof)
        qpos[arm_idx] = q_arm
        articulation.set_qpos(qpos)
        sim = (base.entity_pose.inv() * flange.entity_pose).to_transformation_matrix()
        dh = forward_kinematics(torch.tensor(q_arm)).numpy()
        worst = max(worst, float(np.linalg.norm(sim[:3, 3] - dh[:3, 3])))
        np.testing.assert_allclose(sim[:3, :3], dh[:3, :3], atol=1e-5)
    assert worst <= 1e-5, f"worst flange position error {worst:.2e} m"


def test_urdf_limits_and_masses_equal_constants():
    root = ET.fromstring(build_urdf())
    joints = {j.get("name"): j for j in root.iter("joint")}
    for i, name in enumerate(C.ARM_JOINT_NAMES):
        limit = joints[name].find("limit")
        assert float(limit.get("lower")) == pytest.approx(C.JOINT_POSITION_LIMITS[i][0], abs=1e-9)
        assert float(limit.get("upper")) == pytest.approx(C.JOINT_POSITION_LIMITS[i][1], abs=1e-9)
        assert float(limit.get("velocity")) == pytest.approx(C.JOINT_VELOCITY_LIMITS[i], abs=1e-9)
        assert float(limit.get("effort")) == pytest.approx(C.JOINT_TORQUE_LIMITS[i], abs=1e-9)
    links = {l.get("name"): l for l in root.iter("link")}
    masses = [float(links[n].find("inertial/mass").get("value")) for n in C.ARM_LINK_NAMES[1:]]
    assert masses == pytest.approx(list(C.LINK_MASSES))
    gripper = sum(float(links[n].find("inertial/mass").get("value"))
                  for n in (C.FLANGE_LINK, "left_finger", "right_finger"))
    assert gripper == pytest.approx(C.GRIPPER_MASS)
    for name in C.GRIPPER_JOINT_NAMES:
        assert float(joints[name].find("limit").get("upper")) == pytest.approx(C.GRIPPER_STROKE / 2)


def test_loaded_articulation_keeps_limits(articulation):
    limits = {j.name: j.get_limits()[0] for j in articulation.get_active_joints()}
    for i, name in enumerate(C.ARM_JOINT_NAMES):
        np.testing.assert_allclose(limits[name], C.JOINT_POSITION_LIMITS[i], atol=1e-6)
    masses = {l.name: l.mass for l in articulation.get_links()}
    np.testing.assert_allclose([masses[n] for n in C.ARM_LINK_NAMES[1:]], C.LINK_MASSES, rtol=1e-6)


def test_forward_kinematics_rejects_wrong_joint_count():
    with pytest.raises(ValueError, match="6 joint angles"):
        forward_kinematics(torch.zeros(5))


def test_every_package_folder_is_installed():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    folders = {dist: src for dist, src in config["package-dir"].items()}
    found = set()
    for dist, src in folders.items():
        for init in (ROOT / src).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / src).parts
            found.add(".".join([dist, *rel]))
    assert found <= listed, f"package folders missing from pyproject.toml: {sorted(found - listed)}"


def test_position_jacobian_matches_autograd():
    from bvcf.agents.ur5e.kinematics import forward_kinematics, position_jacobian

    qpos = torch.randn(5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    autograd = torch.func.vmap(torch.func.jacrev(lambda q: forward_kinematics(q)[:3, 3]))(qpos)
    torch.testing.assert_close(position_jacobian(qpos), autograd)
