"""The predictive law's closed loop (analysis/predictive.py): against an independent
time-domain simulation of the law's own recursion, its limits, and the virtual lab."""

from __future__ import annotations

import dataclasses
import math

import msgspec
import numpy as np
import pytest

from analysis import predictive as pr
from analysis.model import SampledLoop, closed_loop_response
from protocol.config import HeadConfig, load_config
from protocol.messages import FixationModel, Optics

MODEL = FixationModel()
LAW = pr.Predictor.from_head(HeadConfig())


def test_the_defaults_meet_the_issue_at_24_5_mm() -> None:
    # Twice the P law's amplitude at 1 Hz, a steady ramp error of at most 20 % of its T/K.
    p = closed_loop_response(MODEL, 1.0)
    g = pr.closed_loop_response(MODEL, LAW, 1.0)
    assert abs(1 - p) / abs(1 - g) > 2.0
    assert pr.ramp_error_per_velocity_s(MODEL, LAW) < 0.2 * 1 / 59.94 / 0.2
    assert pr.stable(MODEL, LAW)


def test_margins_bracket_the_defaults_and_unstable_beyond() -> None:
    m = pr.margins(MODEL, LAW)
    assert m.K_P_per_s[0] < LAW.K_P_per_s < m.K_P_per_s[1]
    assert m.beta[0] < LAW.beta < m.beta[1]
    assert m.delay_s[0] < LAW.delay_s < m.delay_s[1]
    # Just past an edge the loop is unstable; a time-domain run of the law grows there.
    assert not pr.stable(MODEL, dataclasses.replace(LAW, K_P_per_s=m.K_P_per_s[1] * 1.05))
    assert 3.0 < m.peak_hz < 4.5


def _simulate(law: pr.Predictor, freq_hz: float, duration_s: float = 6.0) -> complex:
    """The law's recursion, the motor and the vision path stepped at 565 Hz with exact
    delays (independent of the frequency-domain model): pan / target at freq_hz."""
    from services.head.laws import PredictiveLaw

    dt, field = 1 / 565, 1 / 59.94
    controller = PredictiveLaw(alpha=law.alpha, beta=law.beta, K_P_per_s=law.K_P_per_s,
                               delay_s=law.delay_s, lead_s=law.lead_s, K_V=MODEL.K_V,
                               K_A=MODEL.K_A, field_period_s=field)
    n = int(duration_s / dt)
    t = np.arange(n) * dt
    target = np.sin(2 * np.pi * freq_hz * t)
    pan = np.zeros(n)
    velocity, error, received, stamp = 0.0, 0.0, -1.0, -1.0
    next_field = 0
    latency = MODEL.T_V_s
    for k in range(1, n):
        # A field exposed over [j T, (j + 1) T) is reported `latency` after it began.
        while next_field * field + latency <= t[k]:
            j0 = int(next_field * field / dt)
            j1 = max(j0 + 1, int((next_field + 1) * field / dt))
            error = MODEL.K_V * float(np.mean(target[j0:j1] - pan[j0:j1]))
            received, stamp = t[k], next_field * field + latency
            next_field += 1
        u = controller.command(float(t[k]), float(pan[k - 1]), error, received, stamp)
        decay = math.exp(-dt / MODEL.T_A_s)
        target_dps = MODEL.K_A * u
        pan[k] = pan[k - 1] + target_dps * dt + (velocity - target_dps) * MODEL.T_A_s * (1 - decay)
        velocity = target_dps + (velocity - target_dps) * decay
    late = t > 2.0
    basis = np.column_stack([np.sin(2 * np.pi * freq_hz * t[late]),
                             np.cos(2 * np.pi * freq_hz * t[late])])
    a, b = np.linalg.lstsq(basis, pan[late], rcond=None)[0]
    return complex(a, b)


@pytest.mark.parametrize("freq_hz", [0.5, 1.0, 2.0])
def test_frequency_response_against_a_time_domain_run_of_the_law(freq_hz: float) -> None:
    # The simulation has no transports and reads the pan of the cycle before.
    loop = SampledLoop(vision_transport_s=0.0, plant_delay_s=2 / 565)
    g = complex(pr.closed_loop_response(MODEL, LAW, freq_hz, loop))
    measured = _simulate(LAW, freq_hz)
    # Tolerance: the fundamental-only treatment of the samplers (the aliases are filtered
    # by the motor; a few % at 2 Hz where the estimator's extrapolation amplifies them).
    assert abs(measured) == pytest.approx(abs(g), rel=0.03)
    assert math.degrees(np.angle(measured / g)) == pytest.approx(0.0, abs=3.0)


def test_exports() -> None:
    frd = pr.frequency_response_data(MODEL, LAW, [0.5, 1.0, 2.0])
    assert np.allclose(frd.frdata[0, 0], pr.closed_loop_response(MODEL, LAW, [0.5, 1.0, 2.0]))
    tf = pr.transfer_function(MODEL, LAW)
    _, h = tf.freqresp([2 * np.pi * 0.5])
    assert abs(h[0]) == pytest.approx(abs(pr.closed_loop_response(MODEL, LAW, 0.5)), rel=0.05)


def test_bounds_follow_the_response() -> None:
    b = pr.sinusoid_bound(MODEL, LAW, Optics(), focal_mm=24.5, freq_hz=1.0)
    assert b.max_amplitude_deg * b.error_per_amplitude == pytest.approx(b.limit_deg)
    r = pr.ramp_bound(MODEL, LAW, Optics(), focal_mm=24.5)
    assert pr.ramp_error_deg(MODEL, LAW, r.max_velocity_dps) == pytest.approx(r.limit_deg)
    # A velocity step: the error grows as v t until the estimator sees the motion, so its
    # peak is at least the vision's delay times v, and not much more.
    assert MODEL.T_V_s < pr.velocity_step_error_s(MODEL, LAW) < 2 * MODEL.T_V_s


def test_frequency_response_against_the_virtual_lab() -> None:
    # One short 1 Hz run of the virtual lab with the predictive law, against the model with
    # the lab's timing and the world's own motor (ground truth: pan / target).
    from services.plans import sinusoid
    from services.virtual import VirtualLab, VirtualTiming

    config = load_config(None)
    config = msgspec.structs.replace(config, head=msgspec.structs.replace(
        config.head, law="predictive"))
    lab = VirtualLab.started(config, arm_limit_scale=4.0)
    step = sinusoid(1.0, 1.0, cycles=3)
    run = lab.run(step.params, focal_mm=24.5, folder=None, name=step.name)
    timing = VirtualTiming()
    loop = SampledLoop(field_rate_hz=config.world.field_rate_hz,
                       exposure_s=config.world.exposure_s, latency_s=config.vision.latency_s,
                       vision_transport_s=timing.transport_s,
                       plant_delay_s=timing.plant_delay_s)
    plant = msgspec.structs.replace(config.model, K_A=config.world.K_A,
                                    T_A_s=config.world.T_A_s)
    g = complex(pr.closed_loop_response(config.model, LAW, 1.0, loop, plant))
    assert run.summary.gain == pytest.approx(abs(g), rel=0.03)
    assert run.summary.phase_deg == pytest.approx(math.degrees(np.angle(g)), abs=3.0)


def test_fit_recovers_the_plant_from_reconstructed_gain_and_phase() -> None:
    # Points as the paper's reconstruction measures this law's loop on the world's motor
    # (T_A 22.3 ms, K_A 54.1), the law believing the paper's constants.
    from analysis.identify import SinusoidPoint

    loop = SampledLoop()
    plant = msgspec.structs.replace(MODEL, T_A_s=0.0223, K_A=54.1)
    freqs = [0.3, 0.5, 0.8, 1.0, 1.5, 2.0]
    g = pr.reconstructed_response(MODEL, LAW, freqs, MODEL.T_V_s, loop, plant)
    points = [SinusoidPoint(session=f"s{f}", freq_hz=f, amplitude_deg=1.0, focal_mm=24.5,
                            gain=float(abs(x)), phase_deg=float(np.degrees(np.angle(x))),
                            sigma_gain=0.01, sigma_phase_deg=0.5, cycles=4.0)
              for f, x in zip(freqs, g, strict=True)]
    fitted = pr.fit(points, MODEL, LAW, loop)
    assert fitted.converged and fitted.form == "law"
    assert fitted.T_A_s == pytest.approx(0.0223, rel=1e-4)
    assert fitted.K_A == pytest.approx(54.1, rel=1e-4)
    assert fitted.response([1.0]) == pytest.approx(
        pr.closed_loop_response(MODEL, LAW, [1.0], loop, plant), rel=1e-6)
