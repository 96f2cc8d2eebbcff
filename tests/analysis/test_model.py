"""The paper's models against the paper's numbers and against independent oracles.

Oracles: python-control (closed loop built by `feedback`, the delay as a Pade approximation
of order 12, whose error at 1 Hz for a 50 ms delay is far below 1e-9) and scipy.signal's
discrete-time simulation.
"""

import math

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from analysis.model import (
    closed_loop_response,
    critical_gain,
    discrete_poles,
    discrete_response,
    field_period_s,
    gain_phase_deg,
    loop_gain,
    low_frequency_delay_s,
    ramp_error_per_velocity_s,
    resonance_hz,
    stability_gain,
)
from protocol.messages import FixationModel

PAPER = FixationModel()


def test_critical_and_stability_gains_are_exact() -> None:
    # Paper 5.1: three real poles up to K = 4/27; stable up to K = 0.618 = (sqrt(5) - 1) / 2.
    assert critical_gain() == pytest.approx(4 / 27, abs=1e-6)
    assert stability_gain() == pytest.approx((math.sqrt(5) - 1) / 2, abs=1e-6)


@pytest.mark.parametrize("gain, real_poles", [(0.1, 3), (4 / 27 - 1e-6, 3), (0.15, 1), (0.2, 1)])
def test_pole_structure(gain: float, real_poles: int) -> None:
    poles = discrete_poles(gain)
    assert sum(abs(p.imag) < 1e-4 for p in poles) == real_poles


def test_stability_boundary() -> None:
    assert np.max(np.abs(discrete_poles(0.60))) < 1.0
    assert np.max(np.abs(discrete_poles(0.64))) > 1.0


def test_g_at_1hz_matches_python_control() -> None:
    k = loop_gain(PAPER)
    plant = control.tf([k], [PAPER.T_A_s, 1.0, 0.0])
    delay = control.tf(*control.pade(PAPER.T_V_s, 12))
    closed = control.feedback(plant * delay, 1)
    for f in (0.1, 1.0, 2.0, 4.0):
        expected = complex(closed(2j * np.pi * f))
        assert_allclose(complex(closed_loop_response(PAPER, f)), expected, rtol=1e-9)


def test_g_at_1hz_against_the_paper() -> None:
    # Figure 2 (1 Hz): the camera lags by about 37 deg and overshoots by 15 % (1.2 dB). These
    # are one measured run; the paper's fitted G(s) gives 38.9 deg and +9.7 %, so the
    # tolerance is the gap between the paper's own measurement and its fit.
    gain, phase = gain_phase_deg(PAPER, 1.0)
    assert -phase == pytest.approx(37.0, abs=2.5)
    assert 1.05 < gain < 1.20


def test_low_frequency_behaviour() -> None:
    # Unit gain at low frequency and a delay of 1 / (K_V K_C K_A) = 101 ms (first-order term).
    gain, _ = gain_phase_deg(PAPER, 0.01)
    assert gain == pytest.approx(1.0, abs=1e-3)
    assert low_frequency_delay_s(PAPER) == pytest.approx(1 / (0.9 * 0.2 * 55), rel=1e-4)


def test_resonance_near_2hz() -> None:
    # Section 4.1: "a resonant peak around 2 Hz".
    assert resonance_hz(PAPER) == pytest.approx(2.0, abs=0.15)


def test_ramp_steady_state_error_matches_simulation() -> None:
    # Section 5.2: steady-state error of a unit ramp T / K = (1/59.94) / 0.2 = 0.083 s.
    assert ramp_error_per_velocity_s(PAPER) == pytest.approx(0.0834, abs=1e-4)
    k = PAPER.discrete_gain
    t = field_period_s(PAPER)
    system = signal.dlti([k], [1.0, -1.0, 0.0, k], dt=t)
    n = np.arange(2000)
    ramp = t * n
    _, y = system.output(ramp, n * t)
    assert ramp[-1] - np.ravel(y)[-1] == pytest.approx(t / k, rel=1e-9)


def test_discrete_response_matches_scipy() -> None:
    k = PAPER.discrete_gain
    system = signal.dlti([k], [1.0, -1.0, 0.0, k], dt=field_period_s(PAPER))
    freq = np.array([0.1, 1.0, 5.0])
    _, h = signal.dfreqresp(system, 2 * np.pi * freq * field_period_s(PAPER))
    assert_allclose(discrete_response(PAPER, freq), h, rtol=1e-12)
