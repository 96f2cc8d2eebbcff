"""Identification: the paper's reconstruction of the target from the head's record, and the
G(s) fit recovering known constants."""

import math

import msgspec
import numpy as np
import pytest

from analysis.identify import fit_g_of_s, reconstruct_target
from analysis.model import gain_phase_deg
from protocol.messages import FixationModel

PAPER = FixationModel()


def test_reconstruction_from_the_head_record_alone() -> None:
    # A head record at 565 Hz: the camera follows a 1 Hz target; the error it holds is the
    # (target - camera) of the field exposed T_V earlier, refreshed at 59.94 Hz.
    t = np.arange(0, 4, 1 / 565)
    target = np.sin(2 * math.pi * t)
    camera = 1.1 * np.sin(2 * math.pi * t - 0.68)
    field_times = np.arange(0, 4, 1 / 59.94)
    T_V = 0.05
    latest = np.searchsorted(field_times + T_V, t, side="right") - 1
    valid = latest >= 0
    seen = field_times[np.maximum(latest, 0)]
    error = np.where(valid, np.interp(seen, t, target - camera), 0.0)
    t_rec, reconstructed = reconstruct_target(t, camera, error, T_V)
    truth = np.interp(t_rec, t, target)
    inside = t_rec > 0.2
    # The error is held for up to one field, so the reconstruction is good to about what
    # the target moves in a field (2 pi x 1 deg x 16.7 ms = 0.1 deg) at worst.
    assert np.max(np.abs(reconstructed[inside] - truth[inside])) < 0.11
    assert np.sqrt(np.mean((reconstructed[inside] - truth[inside]) ** 2)) < 0.05


def test_reconstruction_rejects_a_short_record() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        reconstruct_target([0.0], [0.0], [0.0], 0.05)


@pytest.mark.parametrize("fit_T_V", [False, True])
def test_fit_recovers_known_constants(fit_T_V: bool) -> None:
    true = msgspec.structs.replace(PAPER, T_A_s=0.031, K_A=48.0, T_V_s=0.054)
    freq = np.array([0.1, 0.11, 0.125, 0.14, 0.17, 0.2, 0.25, 0.33, 0.5, 1.0, 1.11, 1.25,
                     1.43, 1.67, 2.0, 2.5, 3.33])  # Table 1's periods
    gain, phase = gain_phase_deg(true, freq)
    rng = np.random.default_rng(1)
    gain = gain * (1 + rng.normal(0, 0.01, freq.size))
    phase = phase + rng.normal(0, 0.5, freq.size)
    start = PAPER if fit_T_V else msgspec.structs.replace(PAPER, T_V_s=0.054)
    fit = fit_g_of_s(freq, gain, phase, start, fit_T_V=fit_T_V)
    assert fit.converged
    assert fit.T_A_s == pytest.approx(0.031, rel=0.05)
    assert fit.K_A == pytest.approx(48.0, rel=0.05)
    assert fit.sigma_T_A_s < 0.05 * fit.T_A_s and fit.sigma_K_A < 0.05 * fit.K_A
    if fit_T_V:
        assert fit.delay_s == pytest.approx(0.054, rel=0.05)
    assert fit.residual_rms < 0.03


def test_fit_needs_enough_frequencies() -> None:
    with pytest.raises(ValueError, match="more frequencies"):
        fit_g_of_s([1.0], [1.1], [-39.0], PAPER)
