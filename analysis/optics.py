"""Field of view from focal length, for the documented sensor (protocol.messages.Optics)."""

from __future__ import annotations

import math

from protocol.messages import Optics


def fov_deg(focal_mm: float, sensor_width_mm: float) -> float:
    """Horizontal field of view (the pan direction) of a pinhole camera, in degrees."""
    return math.degrees(2.0 * math.atan(sensor_width_mm / (2.0 * focal_mm)))


def focal_for_half_fov_mm(half_fov_deg: float, sensor_width_mm: float) -> float:
    """The focal length whose half field of view is `half_fov_deg`."""
    return sensor_width_mm / (2.0 * math.tan(math.radians(half_fov_deg)))


def focal_range_text(optics: Optics) -> str:
    return f"{optics.focal_min_mm:g}-{optics.focal_max_mm:g} mm"
