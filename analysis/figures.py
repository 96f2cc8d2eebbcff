"""Every figure fixlab draws, as PNG and SVG (matplotlib): the paper's figures 4, 5 and 7
from an identification, `fixlab validate`'s sweep drawn on figure 5, and an auto-zoomed
run's focal length and visual error (analysis/zoom_run.py).

Only drawing lives here; the numerics never import this module. The sweep is typed by
the small Protocols below (services.validate's Line and Validation satisfy them), so that
this module imports nothing of services/.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import matplotlib

matplotlib.use("Agg")  # files only, never a window

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter

from analysis.bounds import error_per_amplitude
from analysis.identify import Identification, ModelFit, SinusoidPoint
from analysis.model import closed_loop_response, ramp_error_per_velocity_s
from analysis.optics import fov_deg
from analysis.zoom_run import ZoomTrace
from protocol.messages import FixationModel, Optics

PAPER_COLOUR = "C3"  # the paper's numbers are red in every figure
# Figures 4 and 5 span the paper's Table 1 (0.1 to 3.3 Hz) with a margin on a log axis.
FREQ_RANGE_HZ = (0.07, 5.0)
PerAmplitude = Callable[[float], float]  # a control law's |1 - G(i 2 pi f)| at f in Hz
AmplitudeBound = Callable[[float], float]  # the largest amplitude (deg) at f in Hz
MOTOR_COLOUR = "C1"  # the motor's bound and its probes
FAILED_COLOUR = "C7"  # probes whose run failed: no observation of the boundary


def _save(figure: Figure, stem: Path) -> list[Path]:
    """`figure` as stem.png and stem.svg; each `figureN` is `draw_figureN` saved."""
    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    figure.savefig(paths[0], dpi=130, bbox_inches="tight")
    figure.savefig(paths[1], bbox_inches="tight")
    plt.close(figure)
    return paths


def with_sigma(value: object, sigma: object = None, digits: int = 4) -> str:
    """`value ± sigma`, the value rounded where its sigma's second significant digit is;
    the value alone to `digits` significant digits when there is no sigma; "-" for none."""
    if not isinstance(value, int | float) or not math.isfinite(value):
        return "-"
    if not isinstance(sigma, int | float) or not math.isfinite(sigma) or sigma <= 0:
        return f"{value:.{digits}g}"
    decimals = max(0, 1 - math.floor(math.log10(sigma)))
    return f"{value:.{decimals}f} ± {sigma:.{decimals}f}"


def _log_frequency_axis(axes: Axes, low_hz: float, high_hz: float) -> None:
    """A log frequency axis labelled in plain numbers (0.1, 0.2, 0.5, 1, 2 ... Hz)."""
    axes.set_xscale("log")
    axes.set_xlim(low_hz, high_hz)
    decades = 10.0 ** np.arange(np.floor(np.log10(low_hz)), np.ceil(np.log10(high_hz)) + 1)
    ticks = [t for t in np.outer(decades, [1, 2, 5]).ravel() if low_hz <= t <= high_hz]
    axes.xaxis.set_major_locator(FixedLocator(ticks))
    axes.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axes.xaxis.set_minor_formatter(NullFormatter())


P_LAW_COLOUR = "C7"  # the P law, drawn beside another law's curves


def _fit_label(fit: ModelFit, law: str = "p") -> str:
    name = ("fitted G(s)" if fit.form == "paper" else "fitted sampled-data model"
            if fit.form == "sampled" else f"fitted {law}-law model")
    return (f"{name}: T_A = {with_sigma(fit.T_A_s, fit.sigma_T_A_s)} s, "
            f"K_A = {with_sigma(fit.K_A, fit.sigma_K_A)} 1/s")


def _measured_phase_deg(points: Sequence[SinusoidPoint]) -> npt.NDArray[np.float64]:
    phase = np.array([p.phase_deg for p in points])
    return np.where(phase > 30, phase - 360, phase)  # lags below zero, as the paper draws them


def draw_figure4(ident: Identification) -> Figure:
    """Frequency response: the measured points, the fitted models, the paper's G(s) drawn
    over them (dashed, so that it shows where a fit lies on it), and the measured points'
    residuals against each fit. Runs under another law than P: that law's fitted model,
    and the P law's G(s) at the same fitted plant beside it (dashed), for comparison."""
    used = ident.used_sinusoids()
    freq = np.geomspace(*FREQ_RANGE_HZ, 400)
    figure, (top, bottom, gain_res, phase_res) = plt.subplots(
        4, 1, sharex=True, figsize=(7.5, 9.0), height_ratios=[3, 3, 1.3, 1.3])
    candidates = (((ident.paper_fit, "C0"), (ident.sampled_fit, "C2")) if ident.law == "p"
                  else ((ident.law_fit, "C0"),))
    fits = [(fit, colour) for fit, colour in candidates if fit is not None and fit.converged]
    for (fit, colour), width in zip(fits, (4.0, 1.8), strict=False):
        # Wide and light for the first fit, narrower for the second: both show where they agree.
        g = fit.response(freq)
        top.semilogx(freq, 20 * np.log10(np.abs(g)), "-", color=colour, lw=width, alpha=0.6,
                     label=_fit_label(fit, ident.law))
        bottom.semilogx(freq, np.degrees(np.unwrap(np.angle(g))), "-", color=colour, lw=width,
                        alpha=0.6)
    if ident.law == "p":
        # The paper's curve last and on top: thin and dashed, the fits show through its gaps.
        paper = closed_loop_response(FixationModel(), freq)
        top.semilogx(freq, 20 * np.log10(np.abs(paper)), "--", color=PAPER_COLOUR, lw=1.3,
                     zorder=4, label="paper's G(s): T_A = 0.025 s, K_A = 55 1/s")
        bottom.semilogx(freq, np.degrees(np.unwrap(np.angle(paper))), "--", color=PAPER_COLOUR,
                        lw=1.3, zorder=4)
        top.plot([1.0], [20 * np.log10(1.15)], "x", color=PAPER_COLOUR, ms=9, mew=2, zorder=6,
                 label="paper at 1 Hz: +15 % (1.2 dB), -37°")
        bottom.plot([1.0], [-37.0], "x", color=PAPER_COLOUR, ms=9, mew=2, zorder=6)
    else:  # the P law on the same motor: what the other law changes
        plant = fits[0][0].model if fits else ident.known
        p_law = closed_loop_response(plant, freq)
        top.semilogx(freq, 20 * np.log10(np.abs(p_law)), "--", color=P_LAW_COLOUR, lw=1.3,
                     zorder=4, label="the P law's G(s) at the same plant")
        bottom.semilogx(freq, np.degrees(np.unwrap(np.angle(p_law))), "--", color=P_LAW_COLOUR,
                        lw=1.3, zorder=4)
    if used:
        f = np.array([p.freq_hz for p in used])
        gain = np.array([p.gain for p in used])
        sigma_db = 20 / np.log(10) * np.array([p.sigma_gain for p in used]) / gain
        sigma_phase = np.array([p.sigma_phase_deg for p in used])
        phase = _measured_phase_deg(used)
        top.errorbar(f, 20 * np.log10(gain), yerr=sigma_db, fmt="o", mfc="white", color="k",
                     ms=5, zorder=5, label="measured (reconstructed target), ± 1 sigma")
        bottom.errorbar(f, phase, yerr=sigma_phase, fmt="o", mfc="white", color="k", ms=5,
                        zorder=5)
        for fit, colour in fits:
            g = fit.response(f)
            # Side by side, not on top of each other: a small shift along the log axis.
            shift = 1.015 if fit.form == "paper" else 1 / 1.015
            res_db = 20 * np.log10(gain) - 20 * np.log10(np.abs(g))
            res_phase = (phase - np.degrees(np.angle(g)) + 180) % 360 - 180
            gain_res.errorbar(f * shift, res_db, yerr=sigma_db, fmt="o", ms=4, color=colour)
            phase_res.errorbar(f * shift, res_phase, yerr=sigma_phase, fmt="o", ms=4,
                               color=colour)
    for axes in (gain_res, phase_res):
        axes.axhline(0.0, color="k", lw=0.8)
    top.set_ylabel("gain (dB)")
    bottom.set_ylabel("phase (°)")
    gain_res.set_ylabel("gain resid.\n(dB)")
    phase_res.set_ylabel("phase resid.\n(°)")
    phase_res.set_xlabel("target frequency (Hz)")
    top.set_title("Figure 4: frequency response of the fixating system (24.5 mm, 1.34 m)"
                  + ("" if ident.law == "p" else f",\n{ident.law} law"))
    gain_res.set_title("measured - fitted (in the colour of the fit)", fontsize=8, loc="left")
    top.legend(fontsize=7, loc="lower left")
    for axes in (top, bottom, gain_res, phase_res):
        axes.grid(True, which="both", alpha=0.3)
    _log_frequency_axis(phase_res, *FREQ_RANGE_HZ)
    figure.align_ylabels()
    figure.tight_layout()
    return figure


def figure4(ident: Identification, stem: Path) -> list[Path]:
    return _save(draw_figure4(ident), stem)


def _per_amplitude(model: FixationModel, freq_hz: npt.NDArray[np.float64],
                   law: PerAmplitude | None) -> npt.NDArray[np.float64]:
    """|1 - G(i w)| at each frequency: the P law's model's, or `law`'s."""
    return np.array([law(f) if law is not None else error_per_amplitude(model, f)
                     for f in freq_hz])


def _error_contours(axes: Axes, model: FixationModel, freq_hz: npt.NDArray[np.float64],
                    amplitude_deg: npt.NDArray[np.float64], levels_deg: npt.ArrayLike,
                    *, linewidth: float, alpha: float = 1.0, labels: bool,
                    law: PerAmplitude | None = None) -> None:
    """Lines of constant visual error E(w, A) = A |1 - G(i w)| over (frequency, amplitude)."""
    error = np.outer(amplitude_deg, _per_amplitude(model, freq_hz, law))
    lines = axes.contour(freq_hz, amplitude_deg, error, levels=levels_deg, colors="C0",
                         linewidths=linewidth, alpha=alpha)
    if labels:
        axes.clabel(lines, fmt="%d°", fontsize=7,
                    manual=_label_places(model, freq_hz, amplitude_deg, levels_deg, law))


def _label_places(model: FixationModel, freq_hz: npt.NDArray[np.float64],
                  amplitude_deg: npt.NDArray[np.float64], levels_deg: npt.ArrayLike,
                  law: PerAmplitude | None = None) -> list[tuple[float, float]]:
    """One label per contour, inside the axes (matplotlib's own placement cuts some at the
    top edge) and on the lines' falling (right) branch, where they are evenly spaced: near
    the highest frequency, right of Table 1's runs, where a line crosses there below the
    top; the highest lines at the highest frequency where they are still in view."""
    levels = np.atleast_1d(np.asarray(levels_deg, dtype=float))
    per_amplitude = _per_amplitude(model, freq_hz, law)
    top_deg = float(amplitude_deg[-1]) * 0.92
    peak = int(np.argmax(per_amplitude))
    if law is not None:
        # Another law's lines still climb at the right edge, crowded there: its labels go
        # on a diagonal instead, each where its line reaches a higher amplitude.
        places = []
        for k, level in enumerate(levels):
            want_deg = top_deg * (0.12 + 0.8 * k / max(1, len(levels) - 1))
            i = min(range(peak + 1), key=lambda j: abs(level / per_amplitude[j] - want_deg))
            places.append((float(freq_hz[i]), float(level / per_amplitude[i])))
        return places
    right = int(0.93 * (len(freq_hz) - 1))
    in_view = [i for i in range(peak, right + 1) if levels.max() / per_amplitude[i] < top_deg]
    high = in_view[-1] if in_view else peak
    return [(float(freq_hz[i]), float(level / per_amplitude[i]))
            for level in levels
            for i in [right if level / per_amplitude[right] < top_deg else high]]


def _bound_contour(axes: Axes, model: FixationModel, freq_hz: npt.NDArray[np.float64],
                   amplitude_deg: npt.NDArray[np.float64], half_fov_deg: float, *,
                   scale: float = 1.0, style: str = "-", linewidth: float = 2.0,
                   law: PerAmplitude | None = None, colour: str = PAPER_COLOUR) -> None:
    """The line where `scale` E(w, A) reaches half the field of view."""
    error = np.outer(amplitude_deg, _per_amplitude(model, freq_hz, law)) * scale
    axes.contour(freq_hz, amplitude_deg, error, levels=[half_fov_deg], colors=colour,
                 linewidths=linewidth, linestyles=style)


def _legend_below(axes: Axes, columns: int = 2) -> None:
    """The legend under the axes, where it covers no line and no contour label."""
    axes.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncols=columns,
                frameon=False)


def draw_figure5(ident: Identification, *, focal_mm: float = 24.5,
            optics: Optics | None = None, law: PerAmplitude | None = None) -> Figure:
    """Lines of constant visual error over (frequency, amplitude), 1° apart, the
    half-field-of-view bound, and the runs that were made. For runs under another law than
    P, `law` is its |1 - G| at the identified plant: its lines and bound, and the P law's
    bound at the same plant beside it (dotted), on an amplitude axis tall enough for both."""
    optics = optics or Optics()
    fit = ident.fit
    identified = fit is not None and fit.converged
    model = fit.model if fit is not None and identified else (
        FixationModel() if ident.law == "p" else ident.known)
    other = ident.law != "p" and law is not None
    freq = np.geomspace(*FREQ_RANGE_HZ, 300)
    amplitude = np.linspace(0.05, 30.0 if other else 10.0, 300)
    half_fov = fov_deg(focal_mm, optics.sensor_width_mm) / 2
    figure, axes = plt.subplots(figsize=(7, 6))
    _error_contours(axes, model, freq, amplitude, np.arange(1, 16), linewidth=0.8, labels=True,
                    law=law if other else None)
    _bound_contour(axes, model, freq, amplitude, half_fov, law=law if other else None)
    name = f"the {ident.law} law's " if other else ""
    axes.plot([], [], color=PAPER_COLOUR, lw=2, label=f"{name}visual error = FOV/2 at "
                                                       f"{focal_mm:g} mm ({half_fov:.2f}°)")
    if other:  # the P law beside it: how far the other extends the bound
        _bound_contour(axes, model, freq, amplitude, half_fov, colour=P_LAW_COLOUR, style=":",
                       linewidth=1.8)
        axes.plot([], [], color=P_LAW_COLOUR, lw=1.8, ls=":",
                  label="the P law's E = FOV/2 at the same plant")
    axes.plot([], [], color="C0", lw=0.8, label="visual error 1°, 2°, 3° …")
    if ident.sinusoids:
        used = [p for p in ident.sinusoids if not p.problems]
        left = [p for p in ident.sinusoids if p.problems]
        axes.plot([p.freq_hz for p in used], [p.amplitude_deg for p in used], "o", mfc="white",
                  color="k", zorder=5,
                  label="runs used" + (" (Table 1)" if ident.law == "p" else ""))
        if left:
            axes.plot([p.freq_hz for p in left], [p.amplitude_deg for p in left], "x",
                      color=PAPER_COLOUR, mew=2, zorder=5, label="runs left out")
    _log_frequency_axis(axes, *FREQ_RANGE_HZ)
    axes.set_xlabel("target frequency (Hz)")
    axes.set_ylabel("target amplitude (°)")
    axes.set_title("Figure 5: lines of constant visual error ("
                   + (f"{ident.law} law, " if ident.law != "p" else "")
                   + ("identified model" if identified else
                      "paper's model" if ident.law == "p" else "configured model") + ")")
    axes.grid(True, which="both", alpha=0.3)
    _legend_below(axes)
    figure.tight_layout()
    return figure


def figure5(ident: Identification, stem: Path, *, focal_mm: float = 24.5,
            optics: Optics | None = None, law: PerAmplitude | None = None) -> list[Path]:
    return _save(draw_figure5(ident, focal_mm=focal_mm, optics=optics, law=law), stem)


def draw_figure7(ident: Identification) -> Figure:
    """Steady-state ramp error against velocity, one panel per focal length: forward runs
    below zero, backward above (as in the paper), the least-squares lines and the paper's
    T/K; for runs under another law than P, also that law's own steady error per velocity
    (about 0 for the predictive law), dashed."""
    focals = sorted({p.focal_mm for p in ident.ramps})
    # Each panel on its own velocity range: Table 2 goes slower at the longer focal lengths.
    figure, panels = plt.subplots(len(focals), 1, figsize=(7, 1.8 * len(focals) + 1.2),
                                  squeeze=False)
    expected = ident.ramp_slope_expected_s()
    paper = ramp_error_per_velocity_s(ident.known)
    for axes, focal in zip(panels[:, 0], focals, strict=True):
        runs = [p for p in ident.ramps if p.focal_mm == focal and not p.problems]
        for p in runs:
            for i, error in enumerate(p.steady_errors_deg):
                forward = i % 2 == 0  # the stretches alternate, forward first
                axes.plot(p.velocity_dps, error, "o" if forward else "s", mfc="none",
                          color="C0" if forward else "C1", ms=4)
        top = max([p.velocity_dps for p in runs], default=1.0) * 1.05
        speeds = np.linspace(0, top, 2)
        slope = ident.ramp_slopes.get(focal)
        if slope is not None:
            for sign in (1, -1):
                axes.plot(speeds, sign * slope.slope_s * speeds + slope.intercept_deg, "-",
                          color="k", lw=0.8)
            label = f"{focal:g} mm: slope {with_sigma(slope.slope_s, slope.sigma_slope_s)} s"
        else:
            label = f"{focal:g} mm: no slope (fewer than 2 velocities)"
        for sign in (1, -1):
            axes.plot(speeds, sign * paper * speeds, ":", color=PAPER_COLOUR, lw=1.0)
            if ident.law != "p":
                axes.plot(speeds, sign * expected * speeds, "--", color="C2", lw=1.2)
        # The panel's label sits at the upper left, where the lines are near zero: the y
        # range is made symmetric and wide enough that the label clears both lines there.
        reach = max([abs(e) for p in runs for e in p.steady_errors_deg] + [paper * top]) * 1.25
        axes.set_ylim(-reach, reach)
        axes.set_xlim(0, top)
        axes.text(0.015, 0.93, label, transform=axes.transAxes, fontsize=8, va="top",
                  bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.85, "pad": 1.5})
        axes.set_ylabel("error (°)")
        axes.grid(True, alpha=0.3)
    panels[-1, 0].set_xlabel("target velocity (°/s)")
    handles = [
        panels[0, 0].plot([], [], "o", mfc="none", color="C0", label="forward")[0],
        panels[0, 0].plot([], [], "s", mfc="none", color="C1", label="backward")[0],
        panels[0, 0].plot([], [], "-", color="k", lw=0.8, label="least-squares fit")[0],
        panels[0, 0].plot([], [], ":", color=PAPER_COLOUR, label=f"paper's T/K = {paper:.4f} s")[0],
    ]
    if ident.law == "p":
        title = f"expected slope 1/(K_C K_A) = {expected:.4f} s"
    else:
        handles.append(panels[0, 0].plot([], [], "--", color="C2", lw=1.2,
                                         label=f"{ident.law} law's model")[0])
        title = f"{ident.law} law; its model's slope {expected:.4f} s"
    figure.suptitle(f"Figure 7: steady-state ramp error ({title})", fontsize=10)
    # Above the panels, where it hides no point.
    figure.legend(handles=handles, fontsize=7, loc="upper center", ncols=4, frameon=False,
                  bbox_to_anchor=(0.5, 1 - 0.28 / figure.get_figheight()))
    figure.tight_layout(rect=(0, 0, 1, 1 - 0.5 / figure.get_figheight()))
    return figure


def figure7(ident: Identification, stem: Path) -> list[Path]:
    return _save(draw_figure7(ident), stem)


# --- fixlab validate -------------------------------------------------------------------


class SweepProbe(Protocol):
    @property
    def value(self) -> float: ...  # amplitude (deg) or velocity (deg/s)
    @property
    def lost(self) -> bool: ...
    @property
    def max_visual_error_deg(self) -> float: ...
    @property
    def refused(self) -> str: ...
    @property
    def failed(self) -> str: ...  # its run failed: no observation, drawn apart
    @property
    def observed(self) -> bool: ...  # neither refused nor failed: an observation
    @property
    def saturated_share(self) -> float: ...  # of the motion, at a motor limit


class SweepLine(Protocol):
    @property
    def kind(self) -> str: ...  # "sinusoid", "ramp" or "saturation"
    @property
    def freq_hz(self) -> float | None: ...
    @property
    def predicted(self) -> float: ...
    @property
    def half_fov_deg(self) -> float: ...
    @property
    def probes(self) -> Sequence[SweepProbe]: ...
    @property
    def simulated(self) -> float | None: ...
    def crossed(self, probe: Any) -> bool: ...  # a SweepProbe beyond the line's boundary


class Sweep(Protocol):
    @property
    def focal_mm(self) -> float: ...
    @property
    def half_fov_deg(self) -> float: ...
    @property
    def lines(self) -> Sequence[SweepLine]: ...


def draw_validation_figure(validation: Sweep, model: FixationModel, *,
                           law: PerAmplitude | None = None, law_name: str = "",
                           motor: AmplitudeBound | None = None, motor_label: str = ""
                           ) -> Figure:
    """The bound sweep on figure 5: the predicted boundary, the probes, the simulated
    boundary; and the ramps' largest errors against velocity. With `law` (another control
    law's |1 - G|, named `law_name`), its boundary, and the P law's beside it. With `motor`
    (the motor's bound, its onset as `motor_label` says), that bound, and the saturation
    lines' probes and simulated onsets."""
    lines = validation.lines
    sines = [line for line in lines if line.kind == "sinusoid"]
    motors = [line for line in lines if line.kind == "saturation"]
    ramps = [line for line in lines if line.kind == "ramp"]
    figure, panels = plt.subplots(1, 2 if ramps else 1, figsize=(12 if ramps else 7, 5.5),
                                  squeeze=False)
    axes = panels[0, 0]
    top = max([p.value for line in [*sines, *motors] for p in line.probes] + [5.0]) * 1.2
    highest_hz = max([line.freq_hz or 0.0 for line in [*sines, *motors]] + [3.0]) * 1.3
    freq = np.geomspace(0.1, highest_hz, 300)
    amplitude = np.linspace(0.05, top, 300)
    _error_contours(axes, model, freq, amplitude, np.arange(1, 30), linewidth=0.5, alpha=0.5,
                    labels=False, law=law)
    _bound_contour(axes, model, freq, amplitude, validation.half_fov_deg, law=law)
    _bound_contour(axes, model, freq, amplitude, validation.half_fov_deg, scale=model.K_V,
                   style="--", linewidth=1.0, law=law)
    if law is not None:  # the paper's law beside it: how far the other extends the bound
        _bound_contour(axes, model, freq, amplitude, validation.half_fov_deg, colour="C7",
                       style=":", linewidth=1.5)
        axes.plot([], [], color="C7", lw=1.5, ls=":", label="the P law's E = FOV/2")
    axes.plot([], [], color=PAPER_COLOUR, lw=2,
              label=f"predicted: E = FOV/2 ({validation.half_fov_deg:.2f}°)")
    axes.plot([], [], color=PAPER_COLOUR, lw=1, ls="--",
              label="K_V E = FOV/2 (the error in the image)")
    for line in sines:
        f = line.freq_hz
        kept = [p.value for p in line.probes if p.observed and not p.lost]
        lost = [p.value for p in line.probes if p.observed and p.lost]
        failed = [p.value for p in line.probes if p.failed]
        axes.plot([f] * len(kept), kept, "o", mfc="none", color="k", ms=5)
        axes.plot([f] * len(lost), lost, "x", color=PAPER_COLOUR, ms=7)
        axes.plot([f] * len(failed), failed, "+", color=FAILED_COLOUR, ms=8)
        if line.simulated is not None:
            axes.plot([f], [line.simulated], "D", color="C2", ms=7)
    axes.plot([], [], "o", mfc="none", color="k", label="probe: target kept")
    axes.plot([], [], "x", color=PAPER_COLOUR, label="probe: target lost")
    axes.plot([], [], "D", color="C2", label="simulated boundary")
    if any(p.failed for line in [*sines, *motors] for p in line.probes):
        axes.plot([], [], "+", color=FAILED_COLOUR, label="probe: run failed (left out)")
    if motor is not None:
        _motor_bound(axes, motors, motor, motor_label, float(freq[0]), float(freq[-1]), top)
    _log_frequency_axis(axes, float(freq[0]), float(freq[-1]))
    axes.set_xlabel("target frequency (Hz)")
    axes.set_ylabel("target amplitude (°)")
    axes.set_title(f"Sinusoid bound at {validation.focal_mm:g} mm"
                   f"{f', {law_name} law' if law is not None else ''}"
                   f"{' (field of view and motor)' if motors else ''}, validated by simulation")
    axes.grid(True, which="both", alpha=0.3)
    _legend_below(axes)
    if ramps:
        axes = panels[0, 1]
        for i, line in enumerate(ramps):
            axes.axvline(line.predicted, color=PAPER_COLOUR, lw=2,
                         label=("predicted: v T/K = FOV/2" if law is None
                                else "predicted: the turn's error = FOV/2") if i == 0 else None)
            for p in line.probes:
                if not p.failed:  # (a failed run's error measures nothing it claims)
                    axes.plot(p.value, p.max_visual_error_deg, "x" if p.lost else "o",
                              color=PAPER_COLOUR if p.lost else "k", mfc="none")
            if line.simulated is not None:
                axes.axvline(line.simulated, color="C2", ls="--",
                             label="simulated boundary" if i == 0 else None)
            if line.probes:
                speeds = np.linspace(0, max(p.value for p in line.probes) * 1.1, 2)
                # v T/K, with T/K the one that puts the predicted boundary at FOV/2.
                axes.plot(speeds, speeds * line.half_fov_deg / line.predicted, "--",
                          color="C0", label=(("the model's steady error v T/K" if law is None
                                              else "the model's largest error (the turn)")
                                             if i == 0 else None))
        axes.axhline(validation.half_fov_deg, color="C7", ls=":", label="FOV/2")
        axes.plot([], [], "o", mfc="none", color="k", label="probe: target kept")
        axes.plot([], [], "x", color=PAPER_COLOUR, label="probe: target lost")
        axes.set_xlabel("target velocity (°/s)")
        axes.set_ylabel("largest visual error (°)")
        axes.set_title("Constant-velocity bound")
        axes.grid(True, alpha=0.3)
        _legend_below(axes)
    figure.tight_layout()
    return figure


def _motor_bound(axes: Axes, motors: Sequence[SweepLine], motor: AmplitudeBound, label: str,
                 low_hz: float, high_hz: float, top_deg: float) -> None:
    """The motor's predicted bound across the frequencies (from 0.3 Hz: below, its velocity
    bound is far above the field of view's), the saturation lines' probes and onsets."""
    freq = np.geomspace(max(low_hz, 0.3), high_hz, 40)
    bound = np.array([motor(float(f)) for f in freq])
    axes.plot(freq, np.where(bound <= top_deg, bound, np.nan), color=MOTOR_COLOUR, lw=2,
              label=label or "predicted: the motor's bound")
    for line in motors:
        f = line.freq_hz or math.nan
        within = [p.value for p in line.probes if p.observed and not line.crossed(p)]
        beyond = [p.value for p in line.probes if p.observed and line.crossed(p)]
        failed = [p.value for p in line.probes if p.failed]
        axes.plot([f] * len(within), within, "s", mfc="none", color=MOTOR_COLOUR, ms=6)
        axes.plot([f] * len(beyond), beyond, "s", color=MOTOR_COLOUR, ms=6)
        axes.plot([f] * len(failed), failed, "+", color=FAILED_COLOUR, ms=8)
        if line.simulated is not None:
            axes.plot([f], [line.simulated], "*", color=MOTOR_COLOUR, mec="k", ms=13)
    if motors:
        axes.plot([], [], "s", mfc="none", color=MOTOR_COLOUR, label="probe: motor within limits")
        axes.plot([], [], "s", color=MOTOR_COLOUR, label="probe: motor saturated")
        axes.plot([], [], "*", color=MOTOR_COLOUR, mec="k", ms=13,
                  label="simulated onset of saturation")


def validation_figure(validation: Sweep, model: FixationModel, stem: Path, *,
                      law: PerAmplitude | None = None, law_name: str = "",
                      motor: AmplitudeBound | None = None, motor_label: str = ""
                      ) -> list[Path]:
    return _save(draw_validation_figure(validation, model, law=law, law_name=law_name,
                                        motor=motor, motor_label=motor_label), stem)


def draw_zoom_run(trace: ZoomTrace, title: str) -> Figure:
    """An auto-zoomed run: the focal length in use (top) and the visual error against the
    +-FOV/2 band of that moment (bottom), over time in the motion."""
    figure, (focal, error) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    focal.plot(trace.t_s, trace.focal_mm, color="C0", lw=1.2)
    focal.set_ylabel("focal length (mm)")
    focal.set_title(title, fontsize=10)
    error.fill_between(trace.t_s, -trace.half_fov_deg, trace.half_fov_deg, color="C2",
                       alpha=0.18, label="±FOV/2 at the focal length in use")
    error.plot(trace.t_s, trace.error_deg, color=PAPER_COLOUR, lw=0.8, label="visual error")
    if not trace.tracking.all():
        lost = np.where(trace.tracking, np.nan, trace.error_deg)
        error.plot(trace.t_s, lost, color="k", lw=2.0, label="head not tracking")
    error.set_ylabel("visual error (°)")
    error.set_xlabel("time in the motion (s)")
    error.legend(loc="upper right", fontsize=8)
    figure.tight_layout()
    return figure


def zoom_run_figure(trace: ZoomTrace, stem: Path, title: str) -> list[Path]:
    return _save(draw_zoom_run(trace, title), stem)
