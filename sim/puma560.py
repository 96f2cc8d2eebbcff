"""The Puma 560: standard Denavit-Hartenberg kinematics and the limits fixlab uses.

Kinematics are the standard DH parameters of the Puma 560 (Corke, "A robotics toolbox for
MATLAB", 1996; `mdl_puma560`). Joint ranges are that model's `qlim`.

The paper gives no velocity, acceleration or jerk limits, only that its amplitudes were
lowered at higher frequencies to stay within them. fixlab's are a documented choice, set so
that the paper's own runs fit with margin in this layout (Table 1's 0.5 deg at 0.3 s needs
219 deg/s^2 of arc, Table 2's fastest ramp 32 deg/s) and faster ones are refused: joint
speeds 120/120/150/300/300/300 deg/s, accelerations 8x the speed per second, jerks 20x the
acceleration per second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class DHLink:
    a_m: float
    d_m: float
    alpha_rad: float


PUMA560_DH: Final = (
    DHLink(0.0, 0.0, math.pi / 2),
    DHLink(0.4318, 0.0, 0.0),
    DHLink(0.0203, 0.15005, -math.pi / 2),
    DHLink(0.0, 0.4318, math.pi / 2),
    DHLink(0.0, 0.0, -math.pi / 2),
    DHLink(0.0, 0.0, 0.0),
)

# Height of the shoulder (joint 2 axis) above the floor: the Puma 560's pedestal.
PEDESTAL_HEIGHT_M: Final = 0.672
# From the wrist centre (frame 6) to the tool flange face.
FLANGE_OFFSET_M: Final = 0.0563

JOINT_LIMITS_DEG: Final = ((-160, 160), (-45, 225), (-225, 45), (-110, 170), (-100, 100),
                           (-266, 266))
JOINT_SPEED_LIMITS_DPS: Final = (120.0, 120.0, 150.0, 300.0, 300.0, 300.0)
JOINT_ACCEL_LIMITS_DPS2: Final = tuple(8.0 * v for v in JOINT_SPEED_LIMITS_DPS)
JOINT_JERK_LIMITS_DPS3: Final = tuple(20.0 * a for a in JOINT_ACCEL_LIMITS_DPS2)


def dh_transform(link: DHLink, theta_rad: float) -> FloatArray:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha), the standard DH link transform."""
    ct, st = math.cos(theta_rad), math.sin(theta_rad)
    ca, sa = math.cos(link.alpha_rad), math.sin(link.alpha_rad)
    return np.array([
        [ct, -st * ca, st * sa, link.a_m * ct],
        [st, ct * ca, -ct * sa, link.a_m * st],
        [0.0, sa, ca, link.d_m],
        [0.0, 0.0, 0.0, 1.0],
    ])


def flange_in_base(q_rad: npt.ArrayLike) -> FloatArray:
    """Pose (4x4) of the tool flange in the arm's base frame (the floor under joint 1)."""
    pose = np.eye(4)
    pose[2, 3] = PEDESTAL_HEIGHT_M
    for link, theta in zip(PUMA560_DH, np.asarray(q_rad, dtype=np.float64), strict=True):
        pose = pose @ dh_transform(link, float(theta))
    flange = np.eye(4)
    flange[2, 3] = FLANGE_OFFSET_M
    return np.asarray(pose @ flange)


def within_limits(q_rad: npt.ArrayLike) -> bool:
    q_deg = np.degrees(np.asarray(q_rad, dtype=np.float64))
    return all(lo <= q <= hi for q, (lo, hi) in zip(q_deg, JOINT_LIMITS_DEG, strict=True))
