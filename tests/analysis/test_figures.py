"""The figures, drawn from a small identification: what each shows and that nothing in it
hides what it should show (legends clear of points and contour labels, the paper's curve
on top of the fits, a log frequency axis, a residual panel)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.legend import Legend
from matplotlib.lines import Line2D
from matplotlib.text import Text
from matplotlib.transforms import Bbox

from analysis import figures
from analysis.identify import Identification, RampPoint, SinusoidPoint, identify
from analysis.model import SampledLoop, closed_loop_response, ramp_error_per_velocity_s
from protocol.messages import FixationModel

PAPER = FixationModel()
# Table 1 of the paper: (amplitude deg, period s).
TABLE1 = ([(5.0, p) for p in (10, 9, 8, 7, 6, 5)] + [(2.5, p) for p in (4, 3, 2)]
          + [(1.0, p) for p in (1, 0.9, 0.8, 0.7, 0.6)] + [(0.5, p) for p in (0.5, 0.4, 0.3)])
# A few of Table 2's focal lengths, velocities (deg/s) up to where the paper went.
TABLE2 = {19.9: (8.0, 16.0, 24.0, 32.0), 39.8: (4.0, 8.0, 12.0, 16.0), 100.8: (1.0, 3.0, 5.0)}


def small_identification() -> Identification:
    """The paper's model measured with a deterministic 3 % high-frequency distortion (so
    the fit differs from the paper's curve a little, as a real campaign does), and ramps
    whose steady error is the paper's T/K with a small offset."""
    sinusoids = []
    for i, (amplitude, period) in enumerate(TABLE1):
        freq = 1.0 / period
        g = complex(closed_loop_response(PAPER, freq)) * (1 + 0.03 * freq)
        sinusoids.append(SinusoidPoint(
            session=f"sine-{i}", freq_hz=freq, amplitude_deg=amplitude, focal_mm=24.5,
            gain=abs(g), phase_deg=math.degrees(math.atan2(g.imag, g.real)) - 2 * freq,
            sigma_gain=0.01, sigma_phase_deg=1.0, cycles=3.0))
    per_velocity_s = ramp_error_per_velocity_s(PAPER)
    ramps = [RampPoint(session=f"ramp-{focal:g}-{v:g}", focal_mm=focal, velocity_dps=v,
                       steady_errors_deg=(per_velocity_s * v + 0.02, -per_velocity_s * v + 0.02))
             for focal, speeds in TABLE2.items() for v in speeds]
    return identify(sinusoids, ramps, PAPER, SampledLoop())


@pytest.fixture(scope="module")
def ident() -> Identification:
    return small_identification()


def _extent(artist: Legend | Axes | Text, figure: Figure) -> Bbox:
    figure.canvas.draw()
    return artist.get_window_extent(figure.canvas.get_renderer())  # type: ignore[attr-defined]


def _xy(line: Line2D) -> npt.NDArray[np.float64]:
    """A line's data as (n, 2) floats."""
    return np.column_stack([np.asarray(line.get_xdata(), dtype=float),
                            np.asarray(line.get_ydata(), dtype=float)])


def _points_px(axes: Axes) -> list[tuple[float, float]]:
    """Where the data markers (not the lines) are drawn, in display pixels."""
    found = []
    for line in axes.get_lines():
        if line.get_linestyle() == "None" and len(_xy(line)):
            found += [(float(x), float(y)) for x, y in axes.transData.transform(_xy(line))]
    return found


def test_figure4_has_residual_panels_and_the_papers_curve_on_top(ident: Identification) -> None:
    figure = figures.draw_figure4(ident)
    top, _phase, gain_res, phase_res = figure.axes
    assert top.get_xscale() == "log"
    assert "resid" in gain_res.get_ylabel() and "resid" in phase_res.get_ylabel()
    # One residual series per converged fit, small for a fit to nearly the paper's model.
    for axes in (gain_res, phase_res):
        residuals = [line for line in axes.get_lines() if line.get_linestyle() == "None"]
        assert len(residuals) == 2
        assert all(np.max(np.abs(_xy(line)[:, 1])) < 3.0 for line in residuals)
    paper = next(line for line in top.get_lines() if str(line.get_label()).startswith("paper's G"))
    fits = [line for line in top.get_lines() if str(line.get_label()).startswith("fitted")]
    assert len(fits) == 2 and all(paper.get_zorder() > fit.get_zorder() for fit in fits)
    assert paper.get_linestyle() == "--"
    assert "±" in str(fits[0].get_label())


def test_figure5_is_on_a_log_frequency_axis_with_its_legend_outside(
        ident: Identification) -> None:
    figure = figures.draw_figure5(ident)
    axes = figure.axes[0]
    assert axes.get_xscale() == "log"
    legend = axes.get_legend()
    assert legend is not None
    box = _extent(legend, figure)
    assert not box.overlaps(_extent(axes, figure))
    labels = [t for t in axes.texts if t.get_text().endswith("°")]
    assert len(labels) >= 5  # the contours are labelled
    # The slowest runs (0.1 to 0.2 Hz) spread over an eighth of the axis at least (a linear
    # axis to 4 Hz gave them a fortieth).
    runs = next(line for line in axes.get_lines() if line.get_label() == "runs used (Table 1)")
    xy = _xy(runs)
    slow = axes.transData.transform(xy[xy[:, 0] <= 0.2])[:, 0]
    width = _extent(axes, figure).width
    assert (max(slow) - min(slow)) / width > 1 / 8


def test_figure7_legend_and_labels_hide_no_point_and_no_line(ident: Identification) -> None:
    figure = figures.draw_figure7(ident)
    legend = figure.legends[0]
    box = _extent(legend, figure)
    for axes in figure.axes:
        assert not box.overlaps(_extent(axes, figure))
        assert all(not box.contains(x, y) for x, y in _points_px(axes))
        # The panel's label: clear of every fitted and paper line.
        (label,) = axes.texts
        assert "±" in label.get_text() or "no slope" in label.get_text()
        text_box = _extent(label, figure)
        for line in axes.get_lines():
            data = _xy(line)
            if line.get_linestyle() in ("-", ":") and len(data):
                x = np.linspace(data[0, 0], data[-1, 0], 200)
                y = np.interp(x, data[:, 0], data[:, 1])
                path = axes.transData.transform(np.column_stack([x, y]))
                assert not any(text_box.contains(px, py) for px, py in path)


def test_every_figure_is_written_as_png_and_svg(ident: Identification, tmp_path: Path) -> None:
    written = (figures.figure4(ident, tmp_path / "figure4")
               + figures.figure5(ident, tmp_path / "figure5")
               + figures.figure7(ident, tmp_path / "figure7"))
    assert [p.name for p in written] == ["figure4.png", "figure4.svg", "figure5.png",
                                         "figure5.svg", "figure7.png", "figure7.svg"]
    assert all(p.stat().st_size > 10_000 for p in written)
