import math

import numpy as np
import pytest

from analysis.summary import (
    fit_sinusoid,
    gain_phase,
    not_tracking_stretches_s,
    steady_errors,
    summarize_run,
)
from analysis.zoom_run import count_losses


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


def test_a_hold_is_told_from_a_loss_by_how_long_the_head_went_without_tracking() -> None:
    """`fixlab run` said "target lost YES" for a 51 ms hold (a late visual error) as for a
    loss; the zoom table counted it as no loss. Both now read the same stretches."""
    t = np.arange(0.0, 10.0, 1 / 565)
    tracking = np.ones(t.size, dtype=bool)
    tracking[(t >= 2.0) & (t < 2.051)] = False  # a hold
    tracking[(t >= 6.0) & (t < 6.5)] = False  # a loss
    stretches = not_tracking_stretches_s(t, tracking)
    assert stretches == pytest.approx([0.051, 0.5], abs=2 / 565)
    assert count_losses(t, tracking) == 1
    truth = np.sin(2 * math.pi * t)
    summary = summarize_run(kind="sinusoid", freq_hz=1.0, velocity_dps=None, truth_t_s=t,
                            truth_target_deg=truth, truth_pan_deg=truth, record_t_s=t,
                            record_pan_deg=truth, record_error_deg=np.zeros(t.size),
                            record_tracking=tracking, motion_window_truth_s=(0.0, 10.0),
                            motion_window_record_s=(1.0, 10.0))
    assert summary.lost and summary.lost_at_s == pytest.approx(1.0, abs=2 / 565)
    assert summary.longest_not_tracking_s == pytest.approx(0.5, abs=2 / 565)
    assert not_tracking_stretches_s(t[:10], np.zeros(10, dtype=bool)) == [pytest.approx(9 / 565)]
