"""The generated URDF carries the parameters' masses and loads as a 4-joint fixed-base chain."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pybullet as pb
import pytest

from mpmlctl.leo import kinematics as kin
from mpmlctl.leo import params, urdf


def test_masses_and_joints() -> None:
    root = ET.fromstring(urdf.urdf_text())
    masses = [float(m.get("value", "nan")) for m in root.iter("mass")]
    assert sum(masses) == pytest.approx(kin.TOTAL_MASS, abs=1e-12)
    joints = [j.get("name") for j in root.iter("joint")]
    assert tuple(joints) == urdf.JOINT_NAMES
    assert all(j.get("type") == "continuous" for j in root.iter("joint"))


def test_loads_with_the_root_point_where_kinematics_puts_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPMLCTL_CACHE_DIR", str(tmp_path))
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(
            str(urdf.urdf_path()),
            basePosition=urdf.BASE_POSITION,
            useFixedBase=True,
            flags=pb.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=cid,
        )
        assert pb.getNumJoints(body, physicsClientId=cid) == 4
        for j, angle in enumerate(params.STANDING):
            pb.resetJointState(body, j, float(angle), 0.0, physicsClientId=cid)
        # the torso link frame is at the hip; its CoM world position must match the kinematics
        torso_com = pb.getLinkState(body, 2, computeForwardKinematics=True, physicsClientId=cid)[0]
        expected = kin.chain(params.STANDING).com[2]
        assert torso_com[0] == pytest.approx(float(expected[0]), abs=1e-9)
        assert torso_com[2] == pytest.approx(float(expected[1]), abs=1e-9)
        arm_com = pb.getLinkState(body, 3, computeForwardKinematics=True, physicsClientId=cid)[0]
        expected_arm = kin.chain(params.STANDING).com[3]
        assert (arm_com[0], arm_com[2]) == pytest.approx((float(expected_arm[0]), float(expected_arm[1])), abs=1e-9)
    finally:
        pb.disconnect(physicsClientId=cid)
