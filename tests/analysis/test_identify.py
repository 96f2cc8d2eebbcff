"""Identification: the paper's reconstruction of the target from the head's record, and the
G(s) fit recovering known constants."""

import math

import msgspec
import numpy as np
import pytest

from analysis.identify import (
    RampPoint,
    fit_g_of_s,
    fit_ramp_slopes,
    identify,
    measure_sinusoid,
    reconstruct_target,
)
from analysis.model import (
    PADE_ORDER,
    SampledLoop,
    closed_loop_response,
    gain_phase_deg,
    reconstructed_response,
    sampled_closed_loop_response,
    transfer_function,
    transfer_function_coefficients,
)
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


# --- the sampled-data model and its fit ----------------------------------------------------

TABLE1_FREQ = 1 / np.array([10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3])
PLANT = msgspec.structs.replace(PAPER, T_A_s=0.0235, K_A=54.5)


def _measured(model: FixationModel, loop: SampledLoop) -> tuple[np.ndarray, np.ndarray]:
    g = reconstructed_response(model, loop, TABLE1_FREQ, model.T_V_s)
    return np.abs(g), np.degrees(np.angle(g))


def test_sampled_model_tends_to_the_paper_model_without_sampling() -> None:
    # A very fast field rate and no extra delay: the hold vanishes and only T_V is left.
    loop = SampledLoop(field_rate_hz=1e5, exposure_s=1e-5, latency_s=0.050 + 1e-5,
                       vision_transport_s=0.0, control_rate_hz=1e6, plant_delay_s=0.0)
    fast = sampled_closed_loop_response(PAPER, loop, TABLE1_FREQ)
    assert np.allclose(fast, closed_loop_response(PAPER, TABLE1_FREQ), atol=1e-3)


def test_the_sampled_fit_recovers_the_plant_and_the_paper_fit_absorbs_the_hold() -> None:
    loop = SampledLoop()
    gain, phase = _measured(PLANT, loop)
    sampled = fit_g_of_s(TABLE1_FREQ, gain, phase, PAPER, loop=loop)
    assert sampled.converged and sampled.form == "sampled"
    assert sampled.T_A_s == pytest.approx(0.0235, rel=1e-3)
    assert sampled.K_A == pytest.approx(54.5, rel=1e-3)
    paper = fit_g_of_s(TABLE1_FREQ, gain, phase, PAPER)
    # The continuous G(s) puts the controller's hold and the transport into a longer lag.
    assert paper.T_A_s > sampled.T_A_s * 1.02


def test_the_reconstruction_cancels_the_vision_path() -> None:
    # Whatever the field rate, hold and true vision latency, the measured response is the
    # paper's form with the plant path and the assumed T_V.
    slow = SampledLoop(field_rate_hz=25.0, exposure_s=0.01, latency_s=0.08)
    assert np.allclose(reconstructed_response(PLANT, slow, TABLE1_FREQ, 0.05),
                       reconstructed_response(PLANT, SampledLoop(), TABLE1_FREQ, 0.05))
    ideal = SampledLoop(control_rate_hz=1e7, plant_delay_s=0.0)
    assert np.allclose(reconstructed_response(PLANT, ideal, TABLE1_FREQ, 0.05),
                       closed_loop_response(PLANT, TABLE1_FREQ), atol=1e-5)
    # The true response (against the target itself) does depend on the vision path.
    assert not np.allclose(sampled_closed_loop_response(PLANT, slow, TABLE1_FREQ),
                           sampled_closed_loop_response(PLANT, SampledLoop(), TABLE1_FREQ),
                           atol=1e-2)


def test_a_fit_that_ends_at_a_bound_is_not_converged() -> None:
    # A "response" no motor could give (gain 3 at every frequency) drives K_A to its bound.
    flat = np.full(len(TABLE1_FREQ), 3.0)
    fit = fit_g_of_s(TABLE1_FREQ, flat, np.zeros(len(TABLE1_FREQ)), PAPER)
    assert not fit.converged


def test_the_exported_transfer_function_matches_g_and_python_control() -> None:
    control = pytest.importorskip("control")
    from scipy import signal

    fitted = msgspec.structs.replace(PAPER, T_A_s=0.0259, K_A=55.4)
    freq = np.linspace(0.05, 5.0, 300)
    exact = closed_loop_response(fitted, freq)
    _, scipy_g = signal.freqresp(transfer_function(fitted), 2 * np.pi * freq)
    assert np.max(np.abs(scipy_g - exact)) < 1e-6
    # python-control, from its own Pade approximant of the delay.
    num, den = control.pade(fitted.T_V_s, PADE_ORDER)
    k = fitted.K_V * fitted.K_C * fitted.K_A
    delay = control.tf(num, den)
    plant = control.tf([k], [fitted.T_A_s, 1.0, 0.0])
    loop = control.feedback(plant * delay, 1)
    response = loop(2j * np.pi * freq)
    assert np.max(np.abs(response - exact)) < 1e-6
    ours_num, ours_den = transfer_function_coefficients(fitted)
    assert np.max(np.abs(control.tf(ours_num, ours_den)(2j * np.pi * freq) - exact)) < 1e-6


# --- runs and campaigns --------------------------------------------------------------------


def _record(freq_hz: float, seconds: float, *, lose_at_s: float | None = None
            ) -> tuple[np.ndarray, ...]:
    """A head record of a camera following a 1 deg sinusoid as G predicts (gain, phase),
    the error held per field and delayed by T_V."""
    t = np.arange(0.0, seconds, 1 / 565)
    g = complex(closed_loop_response(PAPER, freq_hz))
    w = 2 * math.pi * freq_hz
    target = np.sin(w * t)
    camera = abs(g) * np.sin(w * t + math.atan2(g.imag, g.real))
    fields = np.arange(0.0, seconds, 1 / 59.94)
    latest = np.maximum(np.searchsorted(fields + 0.05, t, side="right") - 1, 0)
    # Each field's error is the mean over its exposure (about its middle).
    error = PAPER.K_V * np.interp(fields[latest] + 0.5 / 59.94, t, target - camera)
    tracking = np.ones(len(t), bool)
    if lose_at_s is not None:
        tracking[t >= lose_at_s] = False
    return t, camera, error, tracking


def test_a_run_is_measured_the_papers_way_with_an_uncertainty() -> None:
    t, camera, error, tracking = _record(1.0, 8.0)
    point = measure_sinusoid("s", t + 1000.0, camera, error, tracking, (1000.0, 1008.0),
                             freq_hz=1.0, amplitude_deg=1.0, T_V_s=0.05, K_V=PAPER.K_V)
    gain, phase = gain_phase_deg(PAPER, 1.0)
    assert not point.problems
    assert point.gain == pytest.approx(float(gain), rel=0.01)
    assert point.phase_deg == pytest.approx(float(phase), abs=1.0)
    assert 0 < point.sigma_gain < 0.02 and 0 < point.sigma_phase_deg < 1.0
    assert point.cycles == pytest.approx(7.0)


def test_lost_short_and_gappy_runs_are_flagged() -> None:
    t, camera, error, tracking = _record(1.0, 8.0, lose_at_s=5.0)
    lost = measure_sinusoid("lost", t, camera, error, tracking, (0.0, 8.0), freq_hz=1.0,
                            amplitude_deg=1.0, T_V_s=0.05, K_V=0.9, gaps=3)
    assert any("lost 5.00 s" in p for p in lost.problems)
    assert any("3 messages" in p for p in lost.problems)
    t, camera, error, tracking = _record(0.2, 6.0)
    short = measure_sinusoid("short", t, camera, error, tracking, (0.0, 6.0), freq_hz=0.2,
                             amplitude_deg=1.0, T_V_s=0.05, K_V=0.9)
    assert any("cycles" in p for p in short.problems)
    ident = identify([lost, short], [], PAPER, SampledLoop())
    assert ident.paper_fit is None
    assert any("lost: left out" in w for w in ident.warnings)
    assert any("need 3" in w for w in ident.warnings)
    with pytest.raises(ValueError, match="nothing identified"):
        ident.model("x")


def test_ramp_slopes_per_focal_length() -> None:
    slope = 0.0916
    points = [RampPoint(session=f"r{v}", focal_mm=f, velocity_dps=v,
                        steady_errors_deg=(slope * v + 0.001, -slope * v + 0.001))
              for f in (19.9, 39.8) for v in (2.0, 5.0, 10.0)]
    points.append(RampPoint(session="bad", focal_mm=39.8, velocity_dps=30.0,
                            steady_errors_deg=(9.0,), problems=("lost",)))
    points.append(RampPoint(session="one", focal_mm=100.8, velocity_dps=2.0,
                            steady_errors_deg=(0.18, -0.18)))
    slopes = fit_ramp_slopes(points)
    assert set(slopes) == {19.9, 39.8}
    for fitted in slopes.values():
        assert fitted.slope_s == pytest.approx(slope, rel=1e-9)
        assert fitted.intercept_deg == pytest.approx(0.001, abs=1e-9)
        assert fitted.points == 6
    ident = identify([], points, PAPER, SampledLoop())
    assert any("100.8 mm: fewer than 2" in w for w in ident.warnings)
