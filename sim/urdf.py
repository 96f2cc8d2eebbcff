"""URDF files of the two arms, written from the Puma 560's DH table (sim/puma560.py).

`python -m sim.urdf` rewrites sim/assets/*.urdf; a test checks the shipped files match.

- `puma560_target.urdf`: the target arm; a flat target plate (its face along the flange's
  z axis) on the flange.
- `puma560_camera.urdf`: the camera arm; a BiSight-like head on the flange: a fixed mount
  (whose rotation the scene sets so the pan axis is vertical), a revolute pan joint about the
  head's z axis, and a camera link at the lens's nodal point.
Links carry inertias (Corke's link masses) and simple visual shapes for SAPIEN's renderer;
no collision shapes, since nothing in the experiment touches anything.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Final
from xml.etree import ElementTree as ET

from sim.puma560 import (
    FLANGE_OFFSET_M,
    JOINT_LIMITS_DEG,
    JOINT_SPEED_LIMITS_DPS,
    PEDESTAL_HEIGHT_M,
    PUMA560_DH,
)

ASSETS: Final = Path(__file__).resolve().parent / "assets"
LINK_MASSES_KG: Final = (5.0, 17.4, 4.8, 0.82, 0.34, 0.09)  # Corke; joint 1's link given 5 kg
JOINT_TORQUE_LIMIT_NM: Final = 500.0
TARGET_LINK: Final = "target"
FLANGE_LINK: Final = "flange"
PAN_JOINT: Final = "pan"
CAMERA_LINK: Final = "camera"
HEAD_MOUNT_JOINT: Final = "head_mount"


def _origin(parent: ET.Element, xyz: tuple[float, float, float],
            rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    ET.SubElement(parent, "origin", xyz=" ".join(f"{v:.6g}" for v in xyz),
                  rpy=" ".join(f"{v:.9g}" for v in rpy))


def _link(robot: ET.Element, name: str, mass_kg: float, shape: tuple[str, dict[str, str]] | None,
          color: str = "0.6 0.6 0.65 1", shape_xyz: tuple[float, float, float] = (0, 0, 0),
          shape_rpy: tuple[float, float, float] = (0, 0, 0)) -> None:
    link = ET.SubElement(robot, "link", name=name)
    inertial = ET.SubElement(link, "inertial")
    _origin(inertial, (0.0, 0.0, 0.0))
    ET.SubElement(inertial, "mass", value=f"{mass_kg:g}")
    i = max(mass_kg * 0.01, 1e-4)
    ET.SubElement(inertial, "inertia", ixx=f"{i:g}", iyy=f"{i:g}", izz=f"{i:g}", ixy="0",
                  ixz="0", iyz="0")
    if shape is not None:
        visual = ET.SubElement(link, "visual")
        _origin(visual, shape_xyz, shape_rpy)
        geometry = ET.SubElement(visual, "geometry")
        ET.SubElement(geometry, shape[0], attrib=shape[1])
        material = ET.SubElement(visual, "material", name=f"{name}_color")
        ET.SubElement(material, "color", rgba=color)


def _joint(robot: ET.Element, name: str, kind: str, parent: str, child: str,
           xyz: tuple[float, float, float], rpy: tuple[float, float, float] = (0, 0, 0),
           limit_deg: tuple[float, float] | None = None, speed_dps: float = 0.0) -> None:
    joint = ET.SubElement(robot, "joint", name=name, type=kind)
    _origin(joint, xyz, rpy)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    if kind == "revolute":
        assert limit_deg is not None
        ET.SubElement(joint, "axis", xyz="0 0 1")
        ET.SubElement(joint, "limit", lower=f"{math.radians(limit_deg[0]):.9g}",
                      upper=f"{math.radians(limit_deg[1]):.9g}",
                      effort=f"{JOINT_TORQUE_LIMIT_NM:g}",
                      velocity=f"{math.radians(speed_dps):.9g}")


def _puma(robot: ET.Element) -> None:
    """base -> link1..link6 -> flange, joints j1..j6 from the DH table."""
    _link(robot, "base", 50.0, ("cylinder", {"radius": "0.1", "length": f"{PEDESTAL_HEIGHT_M}"}),
          shape_xyz=(0, 0, PEDESTAL_HEIGHT_M / 2))
    parent, xyz, rpy = "base", (0.0, 0.0, PEDESTAL_HEIGHT_M), (0.0, 0.0, 0.0)
    for i, (link, mass) in enumerate(zip(PUMA560_DH, LINK_MASSES_KG, strict=True), start=1):
        name = f"link{i}"
        length = max(abs(link.a_m), abs(link.d_m), 0.05)
        _link(robot, name, mass, ("box", {"size": f"0.06 0.06 {length:.4f}"}),
              shape_xyz=(link.a_m / 2, 0, link.d_m / 2))
        _joint(robot, f"j{i}", "revolute", parent, name, xyz, rpy, JOINT_LIMITS_DEG[i - 1],
               JOINT_SPEED_LIMITS_DPS[i - 1])
        parent, xyz, rpy = name, (link.a_m, 0.0, link.d_m), (link.alpha_rad, 0.0, 0.0)
    _link(robot, FLANGE_LINK, 0.05, ("cylinder", {"radius": "0.03", "length": "0.01"}))
    _joint(robot, "flange_fixed", "fixed", parent, FLANGE_LINK,
           (xyz[0], xyz[1], xyz[2] + FLANGE_OFFSET_M), rpy)


def target_arm_urdf(plate_size_m: float, plate_offset_m: float) -> str:
    robot = ET.Element("robot", name="puma560_target")
    _puma(robot)
    _link(robot, TARGET_LINK, 0.05,
          ("box", {"size": f"{plate_size_m:g} {plate_size_m:g} 0.002"}), color="0.9 0.9 0.9 1")
    _joint(robot, "target_fixed", "fixed", FLANGE_LINK, TARGET_LINK, (0.0, 0.0, plate_offset_m))
    return _text(robot)


def camera_arm_urdf(nodal_offset_m: float, pan_limit_deg: float) -> str:
    robot = ET.Element("robot", name="puma560_camera")
    _puma(robot)
    _link(robot, "head_base", 2.0, ("box", {"size": "0.2 0.3 0.08"}), color="0.2 0.2 0.2 1")
    # The scene overrides this mount's rotation so that the pan axis is vertical.
    _joint(robot, HEAD_MOUNT_JOINT, "fixed", FLANGE_LINK, "head_base", (0.0, 0.0, 0.04))
    _link(robot, "pan_link", 1.0, ("cylinder", {"radius": "0.04", "length": "0.1"}),
          color="0.3 0.3 0.3 1")
    _joint(robot, PAN_JOINT, "revolute", "head_base", "pan_link", (0.0, 0.0, 0.1),
           limit_deg=(-pan_limit_deg, pan_limit_deg), speed_dps=360.0)
    _link(robot, CAMERA_LINK, 0.5, ("box", {"size": "0.12 0.05 0.05"}), color="0.1 0.1 0.1 1")
    _joint(robot, "camera_fixed", "fixed", "pan_link", CAMERA_LINK, (nodal_offset_m, 0.0, 0.1))
    return _text(robot)


def _text(robot: ET.Element) -> str:
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"
