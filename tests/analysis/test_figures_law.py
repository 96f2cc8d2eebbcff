"""Figures 4, 5 and 7 for runs under the predictive law: its fitted model's curve with the
P law's at the same plant beside it, its boundary on figure 5 where its bound says with
the P law's beside it, and its own (about zero) steady ramp error on figure 7."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.contour import QuadContourSet

from analysis import figures
from analysis import predictive as pr
from analysis.bounds import sinusoid_bound
from analysis.identify import Identification, RampPoint, SinusoidPoint, identify
from analysis.model import (
    SampledLoop,
    closed_loop_response,
    model_loop,
    ramp_error_per_velocity_s,
)
from protocol.config import HeadConfig
from protocol.messages import FixationModel, Optics

KNOWN = FixationModel()  # what the law believes
PLANT = FixationModel(T_A_s=0.0223, K_A=54.1)  # the motor it drives
LAW = pr.Predictor.from_head(HeadConfig())
FREQS_HZ = (0.25, 0.5, 1.0, 1.5, 2.0, 2.5)


def predictive_identification() -> Identification:
    """Runs as the paper's reconstruction measures this law's loop on PLANT, and ramps
    whose steady error is the small one such runs show (0.002 s x v)."""
    loop = SampledLoop()
    g = pr.reconstructed_response(KNOWN, LAW, FREQS_HZ, KNOWN.T_V_s, loop, PLANT)
    sinusoids = [SinusoidPoint(session=f"s{f}", freq_hz=f, amplitude_deg=1.0, focal_mm=24.5,
                               gain=float(abs(x)), phase_deg=math.degrees(float(np.angle(x))),
                               sigma_gain=0.01, sigma_phase_deg=0.5, cycles=4.0)
                 for f, x in zip(FREQS_HZ, g, strict=True)]
    ramps = [RampPoint(session=f"r{v:g}", focal_mm=39.8, velocity_dps=v,
                       steady_errors_deg=(0.002 * v, -0.002 * v)) for v in (5.0, 10.0)]
    return identify(sinusoids, ramps, KNOWN, loop, law=pr.law_model(KNOWN, LAW, loop))


@pytest.fixture(scope="module")
def ident() -> Identification:
    return predictive_identification()


def _amplitude_at(contours: QuadContourSet, freq_hz: float) -> float:
    """The highest amplitude where a single-level contour crosses `freq_hz`."""
    crossings: list[float] = []
    for path in contours.get_paths():
        vertices = np.asarray(path.vertices, dtype=np.float64)
        f, a = vertices[:, 0], vertices[:, 1]
        for i in range(len(f) - 1):
            if (f[i] - freq_hz) * (f[i + 1] - freq_hz) <= 0 and f[i] != f[i + 1]:
                crossings.append(float(a[i] + (a[i + 1] - a[i]) * (freq_hz - f[i])
                                       / (f[i + 1] - f[i])))
    return max(crossings)


def test_figure4_draws_the_laws_fit_and_the_p_law_beside_it(ident: Identification) -> None:
    fit = ident.law_fit
    assert fit is not None and fit.converged
    figure = figures.draw_figure4(ident)
    top = figure.axes[0]
    lines = {str(line.get_label()): line for line in top.get_lines()}
    law_line = next(line for label, line in lines.items() if "predictive-law model" in label)
    f = np.asarray(law_line.get_xdata(), dtype=float)
    assert np.asarray(law_line.get_ydata()) == pytest.approx(
        20 * np.log10(np.abs(fit.response(f))))
    p_line = lines["the P law's G(s) at the same plant"]
    assert np.asarray(p_line.get_ydata()) == pytest.approx(
        20 * np.log10(np.abs(closed_loop_response(fit.model, f))))
    assert not any("paper at 1 Hz" in label for label in lines)  # the P law's measurement
    assert "predictive law" in top.get_title()
    plt.close(figure)


def test_figure5_draws_the_laws_boundary_where_its_bound_is_and_the_p_laws(
        ident: Identification) -> None:
    fit = ident.law_fit
    assert fit is not None
    model = ident.model("test")
    loop = model_loop(model)
    figure = figures.draw_figure5(
        ident, law=lambda f: pr.error_per_amplitude(model, LAW, f, loop))
    axes = figure.axes[0]
    bounds = [c for c in axes.collections
              if isinstance(c, QuadContourSet) and len(list(c.levels)) == 1]
    law_bound, p_bound = bounds  # the law's (red), then the P law's (dotted grey)
    expected_law = pr.sinusoid_bound(model, LAW, Optics(), focal_mm=24.5, freq_hz=1.0)
    expected_p = sinusoid_bound(model, Optics(), focal_mm=24.5, freq_hz=1.0)
    # (within the contour grid's resolution: 300 amplitudes over 30 deg)
    assert _amplitude_at(law_bound, 1.0) == pytest.approx(expected_law.max_amplitude_deg,
                                                          abs=0.2)
    assert _amplitude_at(p_bound, 1.0) == pytest.approx(expected_p.max_amplitude_deg, abs=0.2)
    assert expected_law.max_amplitude_deg > 2 * expected_p.max_amplitude_deg
    assert axes.get_ylim()[1] >= 30.0  # tall enough for the law's boundary
    plt.close(figure)


def test_figure7_draws_the_laws_own_steady_error(ident: Identification) -> None:
    expected = ident.ramp_slope_expected_s()
    # Almost no steady error: only what the motor's K_A (54.1) short of the law's belief
    # (55) leaves, 1.4 ms against the P law's T/K of 83 ms.
    assert 0 < expected < 0.02 * ramp_error_per_velocity_s(KNOWN)
    figure = figures.draw_figure7(ident)
    axes = figure.axes[0]
    dashed = [(np.asarray(line.get_xdata(), dtype=np.float64),
               np.asarray(line.get_ydata(), dtype=np.float64))
              for line in axes.get_lines() if line.get_linestyle() == "--"]
    drawn = [(x, y) for x, y in dashed if len(x)]  # (not the legend's empty handle)
    assert len(drawn) == 2  # forward and back
    for x, y in drawn:
        assert abs(y[-1] / x[-1]) == pytest.approx(expected)
    assert figure.get_suptitle().startswith("Figure 7") and "predictive law" in (
        figure.get_suptitle())
    plt.close(figure)
