"""A URDF of Leo generated from ``params`` (so the simulator and the CasADi model cannot drift apart).

URDF link frames sit at the *proximal* joint, while ``params`` puts each body frame at the distal
end (FACTS section 1), so CoMs and child-joint origins are shifted by the segment vector here.
Joints are ``continuous`` (no limits, no damping, no friction): the motor model and friction are
applied as torques by the plant. The base link is the foot; load it with ``useFixedBase`` at
``BASE_POSITION`` and with ``URDF_USE_INERTIA_FROM_FILE``. There are no collision shapes (the model
has no contacts); the visuals are only for the GUI.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from mpmlctl.leo import params
from mpmlctl.leo.compiled import cache_dir

BASE_POSITION = params.FOOT.origin
"""World position of the foot link frame (the ankle), m."""
JOINT_NAMES = ("ankle", "knee", "hip", "shoulder")


def _v(vec: tuple[float, float, float]) -> str:
    return " ".join(repr(float(c)) for c in vec)


def _link(
    name: str,
    mass: float,
    com: tuple[float, float, float],
    iyy: float,
    segment: tuple[float, float, float],
    colour: str,
) -> str:
    # Ixx and Izz do not enter planar motion about y; any positive value keeps the simulator happy.
    length = max((segment[0] ** 2 + segment[2] ** 2) ** 0.5, 0.02)
    mid = (segment[0] / 2, 0.0, segment[2] / 2)
    return f"""  <link name="{name}">
    <inertial>
      <origin xyz="{_v(com)}" rpy="0 0 0"/>
      <mass value="{mass!r}"/>
      <inertia ixx="{iyy!r}" ixy="0" ixz="0" iyy="{iyy!r}" iyz="0" izz="{iyy!r}"/>
    </inertial>
    <visual>
      <origin xyz="{_v(mid)}" rpy="0 0 0"/>
      <geometry><box size="0.02 0.05 {length!r}"/></geometry>
      <material name="{name}_colour"><color rgba="{colour}"/></material>
    </visual>
  </link>
"""


def _joint(name: str, parent: str, child: str, origin: tuple[float, float, float], pitch: float = 0.0) -> str:
    return f"""  <joint name="{name}" type="continuous">
    <parent link="{parent}"/>
    <child link="{child}"/>
    <origin xyz="{_v(origin)}" rpy="0 {pitch!r} 0"/>
    <axis xyz="0 1 0"/>
    <dynamics damping="0" friction="0"/>
  </joint>
"""


def _plus(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def urdf_text() -> str:
    """The URDF document."""
    shin, thigh, torso, arm = params.SHIN, params.THIGH, params.TORSO, params.ARM
    parts = [
        '<?xml version="1.0"?>\n<robot name="leo_fb_sl">\n',
        _link(
            "foot",
            params.FOOT.mass,
            params.FOOT.com,
            params.FOOT.iyy,
            (params.TIP_X, 0.0, 0.0),
            "0.3 0.3 0.3 1",
        ),
        _link("shin", shin.mass, _plus(shin.origin, shin.com), shin.iyy, shin.origin, "0.8 0.4 0.1 1"),
        _link("thigh", thigh.mass, _plus(thigh.origin, thigh.com), thigh.iyy, thigh.origin, "0.1 0.4 0.8 1"),
        _link(
            "torso",
            torso.mass,
            _plus(torso.origin, torso.com),
            torso.iyy,
            _plus(torso.origin, (0, 0, 0.12)),
            "0.2 0.7 0.2 1",
        ),
        _link("arm", arm.mass, arm.com, arm.iyy, (2 * arm.com[0], 0.0, 2 * arm.com[2]), "0.7 0.2 0.7 1"),
        _joint("ankle", "foot", "shin", (0.0, 0.0, 0.0)),
        _joint("knee", "shin", "thigh", shin.origin),
        _joint("hip", "thigh", "torso", thigh.origin),
        _joint("shoulder", "torso", "arm", _plus(torso.origin, arm.origin), params.ARM_OFFSET),
        "</robot>\n",
    ]
    return "".join(parts)


def urdf_path() -> Path:
    """Write the URDF to the cache directory (named by its hash) and return the path."""
    text = urdf_text()
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"leo_{hashlib.sha256(text.encode()).hexdigest()[:16]}.urdf"
    if not path.exists():
        tmp = path.with_suffix(f".tmp{id(text)}")
        tmp.write_text(text)
        tmp.replace(path)
    return path
