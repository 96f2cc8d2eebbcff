"""What an auto-zoomed run did (issue 17): its focal length and visual error against time in
the motion, with the half field of view at each moment, and the numbers the bench and the
campaign report quote: the time-averaged and settled focal lengths, losses, the largest
visual error as a fraction of FOV/2, and the longest fixed focal length that would have
held that largest error (the error in degrees does not depend on the focal length, so one
run tells both).

Pure numerics: the time series are passed in (from a live bus or a recorded session).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from analysis.optics import focal_for_half_fov_mm, fov_deg
from analysis.summary import not_tracking_stretches_s
from protocol.messages import Optics

FloatArray = npt.NDArray[np.float64]
SETTLED_S = 2.0  # the settled focal length: the median over the motion's last 2 s
LOST_AFTER_S = 0.1  # the head not tracking for this long is a loss (as the zoom controller)


@dataclass(frozen=True, slots=True)
class ZoomTrace:
    """One run's motion: time from its start, the focal length in use, the visual error
    and FOV/2 there, and whether the head was tracking."""

    t_s: FloatArray
    focal_mm: FloatArray
    error_deg: FloatArray
    half_fov_deg: FloatArray
    tracking: npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class ZoomSummary:
    mean_focal_mm: float  # time-averaged over the motion
    settled_focal_mm: float
    losses: int  # stretches of the motion the head was not tracking for LOST_AFTER_S
    largest_error_deg: float
    largest_error_fraction: float  # of FOV/2 at the focal length of the moment
    fixed_best_mm: float  # the longest fixed focal length whose FOV/2 holds the largest error


def zoom_trace(record_t_s: FloatArray, error_deg: FloatArray, tracking: npt.ArrayLike,
               focal_t_s: FloatArray, focal_mm: FloatArray, window_s: tuple[float, float],
               optics: Optics) -> ZoomTrace:
    """The motion's stretch of the record, each sample at the focal length last set before
    it (the first one before any was set); all times on one clock."""
    t = np.asarray(record_t_s, dtype=np.float64)
    inside = (t >= window_s[0]) & (t <= window_s[1])
    if len(focal_t_s):
        at = np.clip(np.searchsorted(focal_t_s, t[inside], side="right") - 1, 0,
                     len(focal_t_s) - 1)
        focal = np.asarray(focal_mm, dtype=np.float64)[at]
    else:
        focal = np.full(np.count_nonzero(inside), np.nan)
    half = np.array([fov_deg(f, optics.sensor_width_mm) / 2 for f in focal])
    return ZoomTrace(t[inside] - window_s[0], focal, np.asarray(error_deg)[inside], half,
                     np.asarray(tracking, dtype=bool)[inside])


def count_losses(t_s: FloatArray, tracking: npt.NDArray[np.bool_],
                 after_s: float = LOST_AFTER_S) -> int:
    """Stretches where tracking is False for longer than `after_s`."""
    return sum(span_s > after_s for span_s in not_tracking_stretches_s(t_s, tracking))


def summarize(trace: ZoomTrace, optics: Optics, settled_s: float = SETTLED_S) -> ZoomSummary:
    """The numbers of one run (module docstring)."""
    if not len(trace.t_s):
        raise ValueError("no record inside the motion")
    last = trace.t_s >= trace.t_s[-1] - settled_s
    largest = float(np.max(np.abs(trace.error_deg)))
    # The mean over time (the record is evenly sampled, so over samples).
    return ZoomSummary(
        mean_focal_mm=float(np.mean(trace.focal_mm)),
        settled_focal_mm=float(np.median(trace.focal_mm[last])),
        losses=count_losses(trace.t_s, trace.tracking),
        largest_error_deg=largest,
        largest_error_fraction=float(np.max(np.abs(trace.error_deg) / trace.half_fov_deg)),
        fixed_best_mm=min(focal_for_half_fov_mm(largest, optics.sensor_width_mm),
                          optics.focal_max_mm) if largest > 0 else optics.focal_max_mm)
