import math

import numpy as np
import pytest

from analysis.bounds import (
    NotTrackable,
    error_per_amplitude,
    ramp_bound,
    ramp_error_deg,
    recommend_zoom,
    sinusoid_bound,
    sinusoid_error_deg,
)
from analysis.model import closed_loop_response
from analysis.optics import fov_deg
from protocol.messages import FixationModel, Optics

PAPER = FixationModel()
OPTICS = Optics()


def test_error_formula_is_the_papers() -> None:
    # E = A sqrt(1 + |G|^2 - 2 |G| cos(angle G)) (section 4.2), written out independently.
    for f in (0.1, 0.5, 1.0, 2.0, 5.0):
        g = complex(closed_loop_response(PAPER, f))
        paper = 2.0 * math.sqrt(1 + abs(g) ** 2 - 2 * abs(g) * math.cos(np.angle(g)))
        assert sinusoid_error_deg(PAPER, f, 2.0) == pytest.approx(paper, rel=1e-12)


def test_error_symmetric_cases() -> None:
    # Linear and even in amplitude; vanishes for a slow target (G -> 1); with |G| = 1 and a
    # lag of 60 deg the error amplitude equals the target amplitude (an equilateral triangle).
    assert sinusoid_error_deg(PAPER, 1.0, -3.0) == pytest.approx(
        sinusoid_error_deg(PAPER, 1.0, 3.0))
    assert sinusoid_error_deg(PAPER, 1.0, 4.0) == pytest.approx(4 * error_per_amplitude(PAPER, 1.0))
    assert sinusoid_error_deg(PAPER, 1e-4, 5.0) < 1e-3
    g = np.exp(-1j * math.pi / 3)
    assert abs(1 - g) == pytest.approx(1.0)
    assert abs(1 - g) == pytest.approx(abs(1 - np.conj(g)))


def test_fov_of_the_documented_sensor() -> None:
    # 6.4 mm wide sensor at the paper's 24.5 mm: 2 atan(3.2 / 24.5) = 14.88 deg.
    assert fov_deg(24.5, OPTICS.sensor_width_mm) == pytest.approx(14.883, abs=1e-3)


def test_sinusoid_bound_keeps_the_error_at_the_limit() -> None:
    bound = sinusoid_bound(PAPER, OPTICS, focal_mm=24.5, freq_hz=1.0, margin=0.8)
    assert bound.limit_deg == pytest.approx(0.8 * bound.fov_deg / 2)
    error = sinusoid_error_deg(PAPER, 1.0, bound.max_amplitude_deg)
    assert error == pytest.approx(bound.limit_deg, rel=1e-12)


def test_velocity_limit_is_fov_half_times_k_over_t() -> None:
    # Section 5.4: v < FOV/2 * K / T, "six times the field of view per second".
    for focal in (19.9, 39.8, 60.6, 80.5, 100.8):
        bound = ramp_bound(PAPER, OPTICS, focal_mm=focal)
        assert bound.max_velocity_dps == pytest.approx(bound.fov_deg / 2 * 0.2 * 59.94, rel=1e-12)
        assert bound.max_velocity_dps / bound.fov_deg == pytest.approx(6.0, abs=0.01)
        assert ramp_error_deg(PAPER, bound.max_velocity_dps) == pytest.approx(bound.limit_deg)


def test_zoom_is_the_longest_focal_length_in_view() -> None:
    error = ramp_error_deg(PAPER, 30.0)  # 2.5 deg
    choice = recommend_zoom(OPTICS, predicted_error_deg=error, margin=0.8)
    assert not choice.lens_limited
    assert choice.limit_deg == pytest.approx(error, rel=1e-9)
    # A hair longer and the motion no longer fits.
    longer = choice.focal_mm * 1.001
    assert 0.8 * fov_deg(longer, OPTICS.sensor_width_mm) / 2 < error


def test_zoom_capped_by_the_lens_and_refused_beyond_it() -> None:
    slow = recommend_zoom(OPTICS, predicted_error_deg=0.01)
    assert slow.lens_limited and slow.focal_mm == OPTICS.focal_max_mm
    with pytest.raises(NotTrackable, match=r"12\.5-125 mm"):
        recommend_zoom(OPTICS, predicted_error_deg=20.0)


def test_lens_covers_the_papers_focal_lengths() -> None:
    assert OPTICS.focal_max_mm / OPTICS.focal_min_mm == pytest.approx(10.0)
    assert OPTICS.focal_min_mm <= 19.9 and OPTICS.focal_max_mm >= 100.8
