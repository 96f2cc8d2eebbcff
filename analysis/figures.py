"""The paper's figures 4, 5 and 7 from an identification, as PNG and SVG (matplotlib).
Only plotting lives here; the numerics never import this module."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from analysis.bounds import error_per_amplitude
from analysis.identify import Identification, ModelFit
from analysis.model import closed_loop_response, ramp_error_per_velocity_s
from analysis.optics import fov_deg
from protocol.messages import FixationModel, Optics


def _save(figure: Figure, stem: Path) -> list[Path]:
    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    figure.tight_layout()
    figure.savefig(paths[0], dpi=130)
    figure.savefig(paths[1])
    plt.close(figure)
    return paths


def figure4(ident: Identification, stem: Path) -> list[Path]:
    """Frequency response: measured points, the fitted G(s) (both forms), the paper's."""
    used = ident.used_sinusoids()
    freq = np.logspace(np.log10(0.08), np.log10(5.0), 400)
    figure, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(7, 6.5))
    curves: list[tuple[FixationModel, ModelFit | None, str, str, str]] = [
        (FixationModel(), None, "paper's G(s): T_A = 0.025 s, K_A = 55", "C7", "--")]
    for fit, colour in ((ident.paper_fit, "C0"), (ident.sampled_fit, "C2")):
        if fit is not None and fit.converged:
            label = (f"{'fitted G(s)' if fit.form == 'paper' else 'fitted sampled-data model'}"
                     f": T_A = {fit.T_A_s:.4f} s, K_A = {fit.K_A:.1f}")
            curves.append((fit.model, fit, label, colour, "-"))
    for model, fit, label, colour, style in curves:
        g = fit.response(freq) if fit is not None else closed_loop_response(model, freq)
        top.semilogx(freq, 20 * np.log10(np.abs(g)), style, color=colour, label=label)
        bottom.semilogx(freq, np.degrees(np.unwrap(np.angle(g))), style, color=colour)
    if used:
        f = np.array([p.freq_hz for p in used])
        gain = np.array([p.gain for p in used])
        phase = np.array([p.phase_deg for p in used])
        phase = np.where(phase > 30, phase - 360, phase)
        top.errorbar(f, 20 * np.log10(gain), yerr=20 / np.log(10) * np.array(
            [p.sigma_gain for p in used]) / gain, fmt="o", mfc="none", color="k",
            label="measured (reconstructed target)")
        bottom.errorbar(f, phase, yerr=[p.sigma_phase_deg for p in used], fmt="o", mfc="none",
                        color="k")
    top.plot([1.0], [20 * np.log10(1.15)], "x", color="C3", ms=9,
             label="paper at 1 Hz: +15 %, -37 deg")
    bottom.plot([1.0], [-37.0], "x", color="C3", ms=9)
    top.set_ylabel("gain (dB)")
    bottom.set_ylabel("phase (deg)")
    bottom.set_xlabel("target frequency (Hz)")
    top.set_title("Figure 4: frequency response of the fixating system (24.5 mm, 1.34 m)")
    top.legend(fontsize=7, loc="lower left")
    for axes in (top, bottom):
        axes.grid(True, which="both", alpha=0.3)
    return _save(figure, stem)


def figure5(ident: Identification, stem: Path, *, focal_mm: float = 24.5,
            optics: Optics | None = None) -> list[Path]:
    """Lines of constant visual error over (frequency, amplitude), 1 deg apart, the
    half-field-of-view bound, and the runs that were made."""
    optics = optics or Optics()
    fit = ident.paper_fit
    model = fit.model if fit is not None and fit.converged else FixationModel()
    freq = np.linspace(0.05, 4.0, 300)
    amplitude = np.linspace(0.05, 10.0, 300)
    error = np.outer(amplitude, [error_per_amplitude(model, f) for f in freq])
    half_fov = fov_deg(focal_mm, optics.sensor_width_mm) / 2
    figure, axes = plt.subplots(figsize=(7, 5.5))
    lines = axes.contour(freq, amplitude, error, levels=np.arange(1, 16), colors="C0",
                         linewidths=0.8)
    axes.clabel(lines, fmt="%d deg", fontsize=7)
    axes.contour(freq, amplitude, error, levels=[half_fov], colors="C3", linewidths=2)
    axes.plot([], [], color="C3", lw=2, label=f"visual error = FOV/2 at {focal_mm:g} mm "
                                               f"({half_fov:.2f} deg)")
    axes.plot([], [], color="C0", lw=0.8, label="visual error 1, 2, 3 ... deg")
    if ident.sinusoids:
        used = [p for p in ident.sinusoids if not p.problems]
        left = [p for p in ident.sinusoids if p.problems]
        axes.plot([p.freq_hz for p in used], [p.amplitude_deg for p in used], "o", mfc="none",
                  color="k", label="runs (Table 1)")
        if left:
            axes.plot([p.freq_hz for p in left], [p.amplitude_deg for p in left], "x",
                      color="C3", label="runs left out")
    axes.set_xlabel("target frequency (Hz)")
    axes.set_ylabel("target amplitude (deg)")
    identified = fit is not None and fit.converged
    axes.set_title("Figure 5: lines of constant visual error ("
                   + ("identified model" if identified else "paper's model") + ")")
    axes.legend(fontsize=7, loc="upper right")
    axes.grid(True, alpha=0.3)
    return _save(figure, stem)


def figure7(ident: Identification, stem: Path) -> list[Path]:
    """Steady-state ramp error against velocity, one panel per focal length, with the
    least-squares lines and the expected slope."""
    focals = sorted({p.focal_mm for p in ident.ramps})
    figure, panels = plt.subplots(len(focals), 1, sharex=True,
                                  figsize=(6.5, 1.9 * len(focals) + 1), squeeze=False)
    expected = ident.ramp_slope_expected_s()
    paper = ramp_error_per_velocity_s(ident.known)
    for axes, focal in zip(panels[:, 0], focals, strict=True):
        runs = [p for p in ident.ramps if p.focal_mm == focal and not p.problems]
        for p in runs:
            for i, error in enumerate(p.steady_errors_deg):
                v = p.velocity_dps if i % 2 == 0 else -p.velocity_dps
                axes.plot(abs(v), error, "o" if v > 0 else "s", mfc="none",
                          color="C0" if v > 0 else "C1", ms=4)
        top = max([p.velocity_dps for p in runs], default=1.0) * 1.05
        speeds = np.linspace(0, top, 2)
        slope = ident.ramp_slopes.get(focal)
        if slope is not None:
            for sign in (1, -1):
                axes.plot(speeds, sign * slope.slope_s * speeds + slope.intercept_deg, "-",
                          color="k", lw=0.8)
            label = f"{focal:g} mm: slope {slope.slope_s:.4f} s"
        else:
            label = f"{focal:g} mm: no slope"
        for sign in (1, -1):
            axes.plot(speeds, sign * paper * speeds, ":", color="C3", lw=0.8)
        axes.text(0.01, 0.9, label, transform=axes.transAxes, fontsize=8, va="top")
        axes.set_ylabel("error (deg)")
        axes.grid(True, alpha=0.3)
    panels[0, 0].set_title(f"Figure 7: steady-state ramp error (expected {expected:.4f} s, "
                           f"paper's T/K {paper:.4f} s dotted)", fontsize=9)
    panels[0, 0].plot([], [], "o", mfc="none", color="C0", label="forward")
    panels[0, 0].plot([], [], "s", mfc="none", color="C1", label="backward")
    panels[0, 0].plot([], [], "-", color="k", label="least-squares fit")
    panels[0, 0].legend(fontsize=7, loc="lower right")
    panels[-1, 0].set_xlabel("target velocity (deg/s)")
    return _save(figure, stem)
