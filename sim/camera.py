"""The camera's calibrated optics: a pinhole with intrinsics from focal length, sensor size
and pixel grid (protocol.messages.Optics), so that a pixel offset converts exactly to an
angle.

Conventions: the camera frame has x forward (the optical axis), y left, z up, as the head's
links do; the image has u to the right and v down, pixel centres at integer coordinates,
and the principal point at the centre of the grid, ((W - 1) / 2, (H - 1) / 2).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.messages import Optics

FloatArray = npt.NDArray[np.float64]

# From the head's camera frame (x forward, y left, z up) to OpenCV's (x right, y down, z fwd).
CAMERA_TO_CV = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True, slots=True)
class Intrinsics:
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int

    def matrix(self) -> FloatArray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px],
                         [0.0, 0.0, 1.0]])

    def horizontal_angle_deg(self, u_px: float) -> float:
        """The pan-direction angle of image column u (positive: the target is to the left,
        so the camera must pan positively, counter-clockwise seen from above)."""
        return math.degrees(math.atan((self.cx_px - u_px) / self.fx_px))


def intrinsics(optics: Optics, focal_mm: float) -> Intrinsics:
    problem = optics.lens_problem(focal_mm)
    if problem is not None:
        raise ValueError(problem)
    pitch_x_mm = optics.sensor_width_mm / optics.width_px
    pitch_y_mm = optics.sensor_height_mm / optics.height_px
    return Intrinsics(fx_px=focal_mm / pitch_x_mm, fy_px=focal_mm / pitch_y_mm,
                      cx_px=(optics.width_px - 1) / 2.0, cy_px=(optics.height_px - 1) / 2.0,
                      width_px=optics.width_px, height_px=optics.height_px)


def project(points_world: npt.ArrayLike, camera_pose: FloatArray, k: Intrinsics) -> FloatArray:
    """Pixel coordinates (N x 2) of world points seen by a camera at `camera_pose` (4x4)."""
    pts = np.atleast_2d(np.asarray(points_world, dtype=np.float64))
    in_camera = (pts - camera_pose[:3, 3]) @ camera_pose[:3, :3]
    cv = in_camera @ CAMERA_TO_CV.T
    uv = cv[:, :2] / cv[:, 2:3]
    return np.asarray(uv * [k.fx_px, k.fy_px] + [k.cx_px, k.cy_px])


def project_camera_floats(in_camera: Iterable[Iterable[float]], k: Intrinsics
                          ) -> list[tuple[float, float]]:
    """What `project` makes of points already in the camera's frame (its first product),
    in plain floats, for a few points (numpy's per-call cost is most of theirs): the same
    numbers to the bit, as its change of axes is a signed permutation (exact), and
    cx - (y / x) fx is (-y / x) fx + cx in the same IEEE operations."""
    return [(k.cx_px - y / x * k.fx_px, k.cy_px - z / x * k.fy_px) for x, y, z in in_camera]
