"""Performance bounds (sections 4.2 and 5.4) and the zoom recommendation (section 6).

The target stays in view while the visual error stays under half the field of view;
`margin` (0 < margin <= 1) asks for a fraction of that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from analysis.model import closed_loop_response, ramp_error_per_velocity_s
from analysis.optics import focal_for_half_fov_mm, focal_range_text, fov_deg
from protocol.messages import FixationModel, Optics


def error_per_amplitude(model: FixationModel, freq_hz: float) -> float:
    """|1 - G(i w)| = sqrt(1 + |G|^2 - 2 |G| cos(angle G)): visual error per degree of amplitude."""
    return float(np.abs(1.0 - closed_loop_response(model, freq_hz)))


def sinusoid_error_deg(model: FixationModel, freq_hz: float, amplitude_deg: float) -> float:
    """E(w, A): the amplitude of the visual error for a sinusoidal target motion."""
    return abs(amplitude_deg) * error_per_amplitude(model, freq_hz)


def ramp_error_deg(model: FixationModel, velocity_dps: float) -> float:
    """The steady-state visual error for a constant velocity: v T / K."""
    return abs(velocity_dps) * ramp_error_per_velocity_s(model)


@dataclass(frozen=True, slots=True, kw_only=True)
class SinusoidBound:
    focal_mm: float
    fov_deg: float
    limit_deg: float
    freq_hz: float
    gain: float
    phase_deg: float
    error_per_amplitude: float
    max_amplitude_deg: float


@dataclass(frozen=True, slots=True, kw_only=True)
class RampBound:
    focal_mm: float
    fov_deg: float
    limit_deg: float
    max_velocity_dps: float


def limit_deg(focal_mm: float, optics: Optics, margin: float) -> float:
    """margin x half the field of view at this focal length."""
    return margin * fov_deg(focal_mm, optics.sensor_width_mm) / 2.0


def sinusoid_bound(
    model: FixationModel, optics: Optics, *, focal_mm: float, freq_hz: float, margin: float = 1.0
) -> SinusoidBound:
    """The largest sinusoid amplitude at `freq_hz` whose visual error stays within the limit."""
    g = complex(closed_loop_response(model, freq_hz))
    per_amplitude = abs(1.0 - g)
    limit = limit_deg(focal_mm, optics, margin)
    return SinusoidBound(
        focal_mm=focal_mm,
        fov_deg=fov_deg(focal_mm, optics.sensor_width_mm),
        limit_deg=limit,
        freq_hz=freq_hz,
        gain=abs(g),
        phase_deg=math.degrees(math.atan2(g.imag, g.real)),
        error_per_amplitude=per_amplitude,
        max_amplitude_deg=limit / per_amplitude,
    )


def ramp_bound(
    model: FixationModel, optics: Optics, *, focal_mm: float, margin: float = 1.0
) -> RampBound:
    """The largest constant velocity whose steady-state error v T / K stays within the limit."""
    limit = limit_deg(focal_mm, optics, margin)
    return RampBound(
        focal_mm=focal_mm,
        fov_deg=fov_deg(focal_mm, optics.sensor_width_mm),
        limit_deg=limit,
        max_velocity_dps=limit / ramp_error_per_velocity_s(model),
    )


class NotTrackable(ValueError):
    """No focal length of the lens keeps the motion in view."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ZoomChoice:
    focal_mm: float
    fov_deg: float
    limit_deg: float
    predicted_error_deg: float
    lens_limited: bool


def recommend_zoom(
    optics: Optics, *, predicted_error_deg: float, margin: float = 1.0
) -> ZoomChoice:
    """The longest focal length of the lens whose margin x FOV/2 still holds the visual error.

    The visual error in degrees does not depend on the focal length (the model works in
    angles), while the field of view shrinks as the focal length grows, so the answer is the
    focal length whose half field of view is predicted_error / margin, capped by the lens.
    """
    if predicted_error_deg <= 0:
        focal = optics.focal_max_mm
    else:
        half_fov = predicted_error_deg / margin
        focal = (
            focal_for_half_fov_mm(half_fov, optics.sensor_width_mm) if half_fov < 90 else 0.0
        )
    if focal < optics.focal_min_mm:
        widest = limit_deg(optics.focal_min_mm, optics, margin)
        raise NotTrackable(
            f"no focal length in the lens range {focal_range_text(optics)} keeps this motion in "
            f"view: its predicted visual error {predicted_error_deg:.3g} deg exceeds margin x "
            f"FOV/2 = {widest:.3g} deg even at {optics.focal_min_mm:g} mm"
        )
    lens_limited = focal >= optics.focal_max_mm
    focal = min(focal, optics.focal_max_mm)
    return ZoomChoice(
        focal_mm=focal,
        fov_deg=fov_deg(focal, optics.sensor_width_mm),
        limit_deg=limit_deg(focal, optics, margin),
        predicted_error_deg=predicted_error_deg,
        lens_limited=lens_limited,
    )
