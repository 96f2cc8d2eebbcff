"""What a single run showed: the camera's gain and phase against the target for a sinusoid,
the steady-state visual error for a constant-velocity run, and for a motion that changes
during the run (CHANGING_KINDS) only what holds for any motion: the largest visual error,
whether and when the target was lost, and whether it was acquired. Pure numerics."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.messages import CHANGING_KINDS

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SineFit:
    amplitude: float
    phase_rad: float  # of amplitude * sin(w t + phase)
    offset: float
    residual_rms: float


def fit_sinusoid(t_s: npt.ArrayLike, y: npt.ArrayLike, freq_hz: float) -> SineFit:
    """Least-squares fit of a sinusoid of known frequency (plus an offset)."""
    t = np.asarray(t_s, dtype=np.float64)
    values = np.asarray(y, dtype=np.float64)
    if len(t) < 4:
        raise ValueError("a sinusoid fit needs at least 4 samples")
    w = 2 * math.pi * freq_hz
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (s, c, offset), *_ = np.linalg.lstsq(basis, values, rcond=None)
    residual = values - basis @ np.array([s, c, offset])
    return SineFit(amplitude=float(math.hypot(s, c)), phase_rad=float(math.atan2(c, s)),
                   offset=float(offset), residual_rms=float(np.sqrt(np.mean(residual**2))))


# Below this a fitted target amplitude is rounding, not motion (the smallest run is 0.5 deg).
MIN_TARGET_AMPLITUDE_DEG = 1e-6


@dataclass(frozen=True, slots=True)
class GainPhase:
    gain: float
    phase_deg: float  # negative: the camera lags
    target_amplitude_deg: float


def gain_phase(t_s: npt.ArrayLike, target_deg: npt.ArrayLike, camera_deg: npt.ArrayLike,
               freq_hz: float) -> GainPhase:
    """The camera's gain and phase against the target, both sampled at t_s (ValueError when
    the target did not move at that frequency: there is nothing to compare against)."""
    target = fit_sinusoid(t_s, target_deg, freq_hz)
    camera = fit_sinusoid(t_s, camera_deg, freq_hz)
    if not target.amplitude > MIN_TARGET_AMPLITUDE_DEG:
        raise ValueError(f"the target did not move at {freq_hz:g} Hz (fitted amplitude "
                         f"{target.amplitude:.2g} deg): no gain or phase against it")
    phase = math.degrees(camera.phase_rad - target.phase_rad)
    phase = (phase + 180.0) % 360.0 - 180.0
    return GainPhase(gain=camera.amplitude / target.amplitude, phase_deg=phase,
                     target_amplitude_deg=target.amplitude)


# The camera settles onto a ramp within a few of its low-frequency time constants
# (1 / (K_V K_C K_A) = 0.1 s): the steady state is measured after this.
RAMP_SETTLE_S = 0.3


def steady_errors(t_s: npt.ArrayLike, error_deg: npt.ArrayLike,
                  windows_s: list[tuple[float, float]], *, settle_s: float = RAMP_SETTLE_S
                  ) -> list[float]:
    """The mean visual error over each constant-velocity window, after `settle_s`."""
    t = np.asarray(t_s, dtype=np.float64)
    error = np.asarray(error_deg, dtype=np.float64)
    means = []
    for begin, end in windows_s:
        inside = (t >= begin + settle_s) & (t <= end)
        if inside.sum() >= 10:
            means.append(float(np.mean(error[inside])))
    return means


def lost_at_s(t_s: FloatArray, tracking: npt.NDArray[np.bool_],
              window_s: tuple[float, float]) -> float | None:
    """When, from the window's start, the head first stopped tracking within it (None: it
    tracked throughout)."""
    inside = (t_s >= window_s[0]) & (t_s <= window_s[1])
    holding = np.flatnonzero(~tracking[inside])
    return float(t_s[inside][holding[0]] - window_s[0]) if holding.size else None


def not_tracking_stretches_s(t_s: FloatArray, tracking: npt.NDArray[np.bool_]) -> list[float]:
    """How long each stretch of records not tracking lasted: from its first record to its
    last (a single record: 0 s)."""
    stretches: list[float] = []
    since: float | None = None  # when this stretch began
    last = 0.0
    for t, on in zip(t_s, tracking, strict=True):
        if on:
            if since is not None:
                stretches.append(last - since)
            since = None
            continue
        if since is None:
            since = float(t)
        last = float(t)
    if since is not None:
        stretches.append(last - since)
    return stretches


def acquired(t_s: FloatArray, tracking: npt.NDArray[np.bool_],
             window_s: tuple[float, float]) -> bool:
    """Whether the head tracked the target at any time within the window (False: the run
    never saw it, and nothing it recorded measures tracking)."""
    inside = (t_s >= window_s[0]) & (t_s <= window_s[1])
    return bool(np.any(tracking[inside]))


@dataclass(frozen=True, slots=True, kw_only=True)
class RunSummary:
    """What `fixlab run` reports at the end of a motion."""

    kind: str
    max_visual_error_deg: float
    lost: bool
    lost_at_s: float | None  # from the start of the experiment motion
    # The longest the head went without tracking in the motion: a hold for a late visual
    # error lasts tens of ms, a loss lasts (the zoom table counts 0.1 s and more).
    longest_not_tracking_s: float = 0.0
    gain: float | None = None
    phase_deg: float | None = None
    target_amplitude_deg: float | None = None
    steady_errors_deg: tuple[float, ...] = ()  # per constant-velocity segment (forward, back)
    steady_error_per_velocity_s: float | None = None  # mean |error| / v
    # False: the head never tracked the target during the motion; then the gain and phase
    # (None where the truth cannot give them) measure no tracking.
    acquired: bool = True


def summarize_run(*, kind: str, freq_hz: float | None, velocity_dps: float | None,
                  truth_t_s: FloatArray, truth_target_deg: FloatArray, truth_pan_deg: FloatArray,
                  record_t_s: FloatArray, record_pan_deg: FloatArray,
                  record_error_deg: FloatArray, record_tracking: npt.NDArray[np.bool_],
                  motion_window_truth_s: tuple[float, float],
                  motion_window_record_s: tuple[float, float],
                  cruise_windows_record_s: list[tuple[float, float]] | None = None
                  ) -> RunSummary:
    """Summarize a run from the world's ground truth (gain and phase, on the world clock)
    and the head's record (visual errors and tracking, on the head clock). Each window is the
    experiment motion (or, for a ramp, its constant-velocity stretches) on that series' own
    clock. `freq_hz` is a sinusoid's, `velocity_dps` a ramp's; neither is used for the
    changing kinds."""
    in_record = (record_t_s >= motion_window_record_s[0]) & (
        record_t_s <= motion_window_record_s[1])
    errors = record_error_deg[in_record]
    max_error = float(np.max(np.abs(errors))) if errors.size else math.nan
    lost_at = lost_at_s(record_t_s, record_tracking, motion_window_record_s)
    seen = acquired(record_t_s, record_tracking, motion_window_record_s)
    longest = max(not_tracking_stretches_s(record_t_s[in_record], record_tracking[in_record]),
                  default=0.0)
    if kind in CHANGING_KINDS:  # no one frequency or velocity to fit against
        return RunSummary(kind=kind, max_visual_error_deg=max_error, lost=lost_at is not None,
                          lost_at_s=lost_at, longest_not_tracking_s=longest, acquired=seen)
    if kind == "sinusoid":
        assert freq_hz is not None
        # Skip the first cycle: the steady state is what the frequency response describes.
        start = motion_window_truth_s[0] + 1.0 / freq_hz
        window = (truth_t_s >= start) & (truth_t_s <= motion_window_truth_s[1])
        if window.sum() < 10:
            raise ValueError("too few ground-truth samples in the motion to fit a sinusoid")
        try:
            fit: GainPhase | None = gain_phase(truth_t_s[window], truth_target_deg[window],
                                               truth_pan_deg[window], freq_hz)
        except ValueError:
            if seen:
                raise
            fit = None  # a run that never saw the target: said by `acquired`
        return RunSummary(kind=kind, max_visual_error_deg=max_error, lost=lost_at is not None,
                          lost_at_s=lost_at, longest_not_tracking_s=longest,
                          gain=fit.gain if fit else None,
                          phase_deg=fit.phase_deg if fit else None,
                          target_amplitude_deg=fit.target_amplitude_deg if fit else None,
                          acquired=seen)
    assert velocity_dps is not None
    steady = tuple(steady_errors(record_t_s, record_error_deg, cruise_windows_record_s or []))
    per_velocity = (float(np.mean(np.abs(steady))) / velocity_dps) if steady else None
    return RunSummary(kind=kind, max_visual_error_deg=max_error, lost=lost_at is not None,
                      lost_at_s=lost_at, longest_not_tracking_s=longest, steady_errors_deg=steady,
                      steady_error_per_velocity_s=per_velocity, acquired=seen)
