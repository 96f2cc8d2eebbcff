import math

import numpy as np
import pytest

from analysis.summary import fit_sinusoid, gain_phase, steady_errors


def test_sinusoid_fit_recovers_amplitude_phase_offset() -> None:
    t = np.arange(0, 3, 1 / 565)
    y = 2.0 * np.sin(2 * math.pi * 1.5 * t + 0.7) + 0.3
    fit = fit_sinusoid(t, y + np.random.default_rng(0).normal(0, 0.01, t.size), 1.5)
    assert fit.amplitude == pytest.approx(2.0, abs=2e-3)
    assert fit.phase_rad == pytest.approx(0.7, abs=2e-3)
    assert fit.offset == pytest.approx(0.3, abs=2e-3)
    assert fit.residual_rms == pytest.approx(0.01, rel=0.1)


def test_gain_and_lag() -> None:
    t = np.arange(0, 4, 1 / 500)
    target = np.sin(2 * math.pi * t)
    camera = 1.15 * np.sin(2 * math.pi * t - math.radians(37))
    result = gain_phase(t, target, camera, 1.0)
    assert result.gain == pytest.approx(1.15, rel=1e-6)
    assert result.phase_deg == pytest.approx(-37.0, abs=1e-6)


def test_steady_errors_skip_the_settling() -> None:
    t = np.arange(0, 4, 0.002)
    error = np.where(t < 2, 0.9, -0.9) * (1 - np.exp(-(t % 2) / 0.05))
    means = steady_errors(t, error, [(0.0, 1.9), (2.0, 3.9)])
    assert means == pytest.approx([0.9, -0.9], abs=1e-3)
    assert steady_errors(t, error, [(0.0, 0.2)]) == []  # shorter than the settling
