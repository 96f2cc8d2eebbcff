"""System identification from the head controller's record (paper, sections 4 and 4.1).

The head's record holds, at 565 Hz on the head's clock, the pan angle read now and the
latest visual error, which describes the scene T_V ago. So the target angle at t is the pan
angle at t plus the visual error reported T_V later, from this one record alone: no other
machine's clock is involved. A frequency response measured that way is fitted with the
paper's G(s) by nonlinear least squares, for T_A and K_A with K_V, K_C and T_V known (or T_V
as well).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import msgspec
import numpy as np
import numpy.typing as npt

from analysis.model import (
    SampledLoop,
    closed_loop_response,
    reconstructed_response,
    sampled_closed_loop_response,
)
from analysis.summary import (
    RAMP_SETTLE_S,
    fit_sinusoid,
    gain_phase,
    lost_at_s,
    steady_errors,
)
from protocol.messages import FixationModel

FloatArray = npt.NDArray[np.float64]
# A law's closed-loop response for a plant model, at frequencies in Hz.
Response = Callable[[FixationModel, FloatArray], npt.NDArray[np.complex128]]


def reconstruct_target(t_s: npt.ArrayLike, pan_deg: npt.ArrayLike, error_deg: npt.ArrayLike,
                       T_V_s: float, K_V: float = 1.0) -> tuple[FloatArray, FloatArray]:
    """Target angle at each record time t for which a record T_V later exists:
    pan(t) + error(t + T_V) / K_V, the error taken from the last record at or before
    t + T_V (the error is held between fields). Returns (t, target)."""
    t = np.asarray(t_s, dtype=np.float64)
    pan = np.asarray(pan_deg, dtype=np.float64)
    error = np.asarray(error_deg, dtype=np.float64)
    if not (len(t) == len(pan) == len(error)) or len(t) < 2:
        raise ValueError("the record needs at least 2 samples of time, pan and error")
    later = np.searchsorted(t, t + T_V_s, side="right") - 1
    usable = t + T_V_s <= t[-1]
    return t[usable], pan[usable] + error[later[usable]] / K_V


@dataclass(frozen=True, slots=True, kw_only=True)
class ModelFit:
    """Estimates of the actuation constants (and T_V, when asked), with one-sigma
    uncertainties from the fit's Jacobian, and the residual. `form` is "paper" (the
    continuous G(s)) or "sampled" (with the loop's sampling, holds and delays)."""

    form: str
    model: FixationModel
    loop: SampledLoop | None
    T_A_s: float
    K_A: float
    delay_s: float  # T_V
    sigma_T_A_s: float
    sigma_K_A: float
    sigma_delay_s: float | None  # None: T_V was held fixed
    residual_rms: float  # of |G_measured - G_model|
    converged: bool
    message: str
    # Another control law's closed loop (form "law"): the camera's response for a plant
    # model (analysis/predictive.py fit).
    law_response: Response | None = dataclasses.field(default=None, compare=False)

    def response(self, freq_hz: npt.ArrayLike) -> npt.NDArray[np.complex128]:
        """The fitted model's closed-loop response (the camera against the true target)."""
        if self.law_response is not None:
            return self.law_response(self.model, np.asarray(freq_hz, dtype=np.float64))
        if self.loop is None:
            return closed_loop_response(self.model, freq_hz)
        return sampled_closed_loop_response(self.model, self.loop, freq_hz)


# A fit whose model misses the measured response by more than this (of |G| ~ 1), on
# average, does not describe it: it is reported as not converged.
MAX_RESIDUAL = 0.1


def fit_g_of_s(freq_hz: npt.ArrayLike, gain: npt.ArrayLike, phase_deg: npt.ArrayLike,
               known: FixationModel, *, fit_T_V: bool = False,
               loop: SampledLoop | None = None,
               point_loops: Sequence[SampledLoop] | None = None,
               law: tuple[Response, Response] | None = None) -> ModelFit:
    """Fit a model to a measured frequency response (complex residuals, scipy
    least_squares), starting from `known`'s T_A and K_A. Without `loop`, the paper's G(s)
    (and T_V with fit_T_V); with it, the sampled-data model as the paper's reconstruction
    measures it (reconstructed_response, T_V = known.T_V_s), the loop's timing known: each
    point's own from `point_loops` (the timing its run had), else `loop`'s. With
    `law` (its response as the reconstruction measures it, and the camera's), another
    control law's model, for the plant's T_A and K_A (form "law")."""
    # (imported here, as each fit's: SciPy's import takes seconds, and a run's summary, the
    # head's predictive law and the CLI import this module without fitting)
    from scipy.optimize import least_squares

    f = np.asarray(freq_hz, dtype=np.float64)
    measured = np.asarray(gain, dtype=np.float64) * np.exp(
        1j * np.radians(np.asarray(phase_deg, dtype=np.float64)))
    third = fit_T_V and loop is None
    if len(f) < (3 if third else 2):
        raise ValueError(f"a fit of {'3' if third else '2'} parameters needs more "
                         f"frequencies than the {len(f)} given")

    def split(p: FloatArray) -> tuple[FixationModel, SampledLoop | None]:
        model = msgspec.structs.replace(known, T_A_s=float(p[0]), K_A=float(p[1]))
        if loop is None:
            return (msgspec.structs.replace(model, T_V_s=float(p[2])) if third else model), None
        return model, loop

    if point_loops is not None and len(point_loops) != len(f):
        raise ValueError(f"{len(point_loops)} loops for {len(f)} frequencies")
    # The points of each distinct loop together (one array call each).
    by_loop: dict[SampledLoop, npt.NDArray[np.intp]] = {}
    if loop is not None:
        owners = list(point_loops) if point_loops is not None else [loop] * len(f)
        for each in dict.fromkeys(owners):
            by_loop[each] = np.array([i for i, o in enumerate(owners) if o == each])

    def sampled_response(model: FixationModel) -> npt.NDArray[np.complex128]:
        g = np.empty(len(f), dtype=np.complex128)
        for each, index in by_loop.items():
            g[index] = reconstructed_response(model, each, f[index], known.T_V_s)
        return g

    def residual(p: FloatArray) -> FloatArray:
        model, sampled = split(p)
        g = (law[0](model, f) if law is not None
             else closed_loop_response(model, f) if sampled is None
             else sampled_response(model))
        diff = g - measured
        return np.concatenate([diff.real, diff.imag])

    start = [known.T_A_s, known.K_A] + ([known.T_V_s] if third else [])
    bounds = ([1e-4, 1.0] + ([0.0] if third else []), [1.0, 1000.0] + ([0.5] if third else []))
    result = least_squares(residual, start, bounds=bounds, x_scale="jac")
    dof = max(1, 2 * len(f) - len(start))
    rss = float(np.sum(result.fun**2))
    try:
        covariance = np.linalg.inv(result.jac.T @ result.jac) * rss / dof
        sigma = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    except np.linalg.LinAlgError:
        sigma = np.full(len(start), math.inf)
    model, sampled = split(result.x)
    at_bound = any(math.isclose(x, b, rel_tol=1e-6) for x, lo, hi in
                   zip(result.x, *bounds, strict=True) for b in (lo, hi))
    residual_rms = math.sqrt(rss / (2 * len(f)))
    describes = residual_rms < MAX_RESIDUAL
    converged = (bool(result.success) and bool(np.all(np.isfinite(sigma))) and not at_bound
                 and describes)
    message = str(result.message) + (" (a parameter ended at its bound)" if at_bound else "") \
        + ("" if describes else f" (residual {residual_rms:.3f}: the model does not describe "
                                "the data)")
    return ModelFit(form="law" if law is not None else "paper" if loop is None else "sampled",
                    law_response=law[1] if law is not None else None, model=model, loop=sampled,
                    T_A_s=model.T_A_s, K_A=model.K_A,
                    delay_s=model.T_V_s,
                    sigma_T_A_s=float(sigma[0]), sigma_K_A=float(sigma[1]),
                    sigma_delay_s=float(sigma[2]) if third else None,
                    residual_rms=residual_rms, converged=converged,
                    message=message)


def fit_loop_delay(freq_hz: npt.ArrayLike, gain: npt.ArrayLike, phase_deg: npt.ArrayLike,
                   known: FixationModel) -> tuple[float, float]:
    """The loop delay T_V (s) that, with `known`'s other constants, best gives a measured
    closed-loop response (complex residuals of the paper's G(s), one or more frequencies),
    and its one-sigma. Near the resonance (~2 Hz) a few ms move the gain and phase well
    beyond a run's noise; at 1 Hz 6 ms move the phase by only 0.3 deg."""
    f = np.asarray(freq_hz, dtype=np.float64)
    measured = np.asarray(gain, dtype=np.float64) * np.exp(
        1j * np.radians(np.asarray(phase_deg, dtype=np.float64)))

    from scipy.optimize import least_squares

    def residual(p: FloatArray) -> FloatArray:
        diff = closed_loop_response(msgspec.structs.replace(known, T_V_s=float(p[0])), f) \
            - measured
        return np.concatenate([diff.real, diff.imag])

    result = least_squares(residual, [known.T_V_s], bounds=([0.0], [0.5]), x_scale="jac")
    rss = float(np.sum(result.fun**2))
    jtj = float((result.jac.T @ result.jac)[0, 0])
    sigma = math.sqrt(rss / max(1, 2 * len(f) - 1) / jtj) if jtj > 0 else math.inf
    return float(result.x[0]), sigma


# --- one run's measurement --------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class LoopTiming:
    """The loop timing a run had, as the sampled-data fit takes it: `source` "measured" (its
    plant delay from the session's recorded timing) or "modelled" (from the lab's model of
    its timing); `detail` says from what, for the user."""

    loop: SampledLoop
    source: str
    detail: str


def median_loop(timings: Sequence[LoopTiming]) -> SampledLoop:
    """One loop for runs that each had their own (one at least): the median of each delay.
    What draws a fit's response and what another law's model takes."""
    if not timings:
        raise ValueError("no runs' loop timing to take the median of")
    first = timings[0].loop
    return dataclasses.replace(first, **{
        name: float(np.median([getattr(t.loop, name) for t in timings]))
        for name in ("latency_s", "vision_transport_s", "plant_delay_s")})


@dataclass(frozen=True, slots=True, kw_only=True)
class SinusoidPoint:
    """One sinusoid run's point of the frequency response, measured the paper's way, with
    an approximate one-sigma uncertainty (from the fits' residuals, counting one independent
    sample per video field) and, where ground truth was recorded, the same against it."""

    session: str
    freq_hz: float
    amplitude_deg: float
    focal_mm: float
    gain: float
    phase_deg: float
    sigma_gain: float
    sigma_phase_deg: float
    cycles: float  # cycles used (the start transient is skipped)
    reconstruction_rms_deg: float | None = None  # reconstructed target - true target
    truth_gain: float | None = None
    truth_phase_deg: float | None = None
    problems: tuple[str, ...] = ()  # why it is left out of the fits (empty: used)
    # The loop's timing in this run, as the sampled-data fit takes it for this point (None:
    # the identification's loop).
    timing: LoopTiming | None = None


MIN_CYCLES = 2.0  # after the skipped start
# The start transient rings at the loop's ~2 Hz resonance for about a second: the fit
# starts after the first cycle or this, whichever is later.
SKIP_AT_LEAST_S = 1.0


def _record_problems(t_s: FloatArray, tracking: npt.NDArray[np.bool_],
                     window_s: tuple[float, float], gaps: int) -> list[str]:
    """What makes a run's head record unfit for a fit: gaps, or a lost target."""
    problems = []
    if gaps:
        problems.append(f"{gaps} messages of the head record missing")
    lost_at = lost_at_s(t_s, tracking, window_s)
    if lost_at is not None:
        problems.append(f"the target was lost {lost_at:.2f} s into the motion")
    return problems


def _sigma_relative(fit_residual_rms: float, amplitude: float, fields: float) -> float:
    return fit_residual_rms / amplitude * math.sqrt(2.0 / max(fields, 1.0))


def measure_sinusoid(session: str, t_s: FloatArray, pan_deg: FloatArray, error_deg: FloatArray,
                     tracking: npt.NDArray[np.bool_], window_s: tuple[float, float], *,
                     freq_hz: float, amplitude_deg: float, T_V_s: float, K_V: float,
                     focal_mm: float = 24.5,
                     field_rate_hz: float = 59.94, gaps: int = 0,
                     truth: tuple[FloatArray, FloatArray, FloatArray, tuple[float, float]]
                     | None = None) -> SinusoidPoint:
    """Gain and phase of one run from the head's record alone: the camera (pan) against
    the target reconstructed as pan(t) + error(t + T_V) / K_V, both fitted with a sinusoid
    of the known frequency over the motion window (on the record's clock) without its
    start (the first cycle, or SKIP_AT_LEAST_S). `truth` = (t, target, pan, window) on
    the world's clock, to compare."""
    problems = _record_problems(t_s, tracking, window_s, gaps)
    skip_s = max(1.0 / freq_hz, SKIP_AT_LEAST_S)
    begin, end = window_s[0] + skip_s, window_s[1]
    cycles = (end - begin) * freq_hz
    if cycles < MIN_CYCLES - 0.01:  # (clocks drift: 2 cycles may measure 1.99997)
        problems.append(f"only {cycles:.1f} cycles after the start (need {MIN_CYCLES:g})")
    t_rec, target = reconstruct_target(t_s, pan_deg, error_deg, T_V_s, K_V)
    pan_at = np.interp(t_rec, t_s, pan_deg)
    use = (t_rec >= begin) & (t_rec <= end)
    if use.sum() < 20:
        return SinusoidPoint(session=session, freq_hz=freq_hz, amplitude_deg=amplitude_deg,
                             focal_mm=focal_mm, gain=math.nan, phase_deg=math.nan,
                             sigma_gain=math.nan, sigma_phase_deg=math.nan, cycles=cycles,
                             problems=(*problems, "too few record samples in the motion"))
    measured = gain_phase(t_rec[use], target[use], pan_at[use], freq_hz)
    target_fit = fit_sinusoid(t_rec[use], target[use], freq_hz)
    camera_fit = fit_sinusoid(t_rec[use], pan_at[use], freq_hz)
    fields = (end - begin) * field_rate_hz
    relative = math.hypot(_sigma_relative(target_fit.residual_rms, target_fit.amplitude, fields),
                          _sigma_relative(camera_fit.residual_rms, camera_fit.amplitude, fields))
    truth_gain = truth_phase = rms = None
    if truth is not None:
        tt, true_target, true_pan, truth_window = truth
        on = (tt >= truth_window[0] + skip_s) & (tt <= truth_window[1])
        if on.sum() >= 10:
            true = gain_phase(tt[on], true_target[on], true_pan[on], freq_hz)
            truth_gain, truth_phase = true.gain, true.phase_deg
            # The reconstruction against the truth, aligned by the pan angle they share
            # (the clocks differ): the shift that best matches the record's pan to the truth's.
            shift = _clock_shift(t_rec[use], pan_at[use], tt, true_pan,
                                 guess=truth_window[0] - window_s[0])
            true_at = np.interp(t_rec[use] + shift, tt, true_target)
            rms = float(np.sqrt(np.mean((target[use] - true_at) ** 2)))
    return SinusoidPoint(session=session, freq_hz=freq_hz, amplitude_deg=amplitude_deg,
                         focal_mm=focal_mm, gain=measured.gain, phase_deg=measured.phase_deg,
                         sigma_gain=measured.gain * relative,
                         sigma_phase_deg=math.degrees(relative), cycles=cycles,
                         reconstruction_rms_deg=rms, truth_gain=truth_gain,
                         truth_phase_deg=truth_phase, problems=tuple(problems))


def _clock_shift(t_a: FloatArray, y_a: FloatArray, t_b: FloatArray, y_b: FloatArray, *,
                 guess: float) -> float:
    """The offset d, near `guess`, for which y_b(t + d) best matches y_a(t)."""
    from scipy.optimize import minimize_scalar

    def cost(d: float) -> float:
        return float(np.mean((np.interp(t_a + d, t_b, y_b) - y_a) ** 2))

    grid = guess + np.linspace(-0.2, 0.2, 201)
    best = float(grid[np.argmin([cost(d) for d in grid])])
    found = minimize_scalar(cost, bounds=(best - 0.01, best + 0.01), method="bounded")
    return float(found.x)


@dataclass(frozen=True, slots=True, kw_only=True)
class RampPoint:
    """One constant-velocity run: the steady-state visual error of each constant-velocity
    stretch (forward, then back), from the head's record."""

    session: str
    focal_mm: float
    velocity_dps: float
    steady_errors_deg: tuple[float, ...]  # signed, one per stretch
    problems: tuple[str, ...] = ()


def measure_ramp(session: str, t_s: FloatArray, error_deg: FloatArray,
                 tracking: npt.NDArray[np.bool_], window_s: tuple[float, float],
                 cruise_s: list[tuple[float, float]], *, focal_mm: float, velocity_dps: float,
                 gaps: int = 0) -> RampPoint:
    """The steady errors of a ramp run; `cruise_s` are the constant-velocity stretches on
    the record's clock."""
    problems = _record_problems(t_s, tracking, window_s, gaps)
    steady = steady_errors(t_s, error_deg, cruise_s)
    if len(steady) < len(cruise_s) or not steady:
        problems.append("a constant-velocity stretch too short for a steady state (> "
                        f"{RAMP_SETTLE_S:g} s of settling needed)")
    return RampPoint(session=session, focal_mm=focal_mm, velocity_dps=velocity_dps,
                     steady_errors_deg=tuple(steady), problems=tuple(problems))


@dataclass(frozen=True, slots=True, kw_only=True)
class RampSlope:
    """The least-squares line of steady-state error against signed target velocity, for
    one focal length (forward runs give one sign, backward the other)."""

    focal_mm: float
    slope_s: float
    sigma_slope_s: float
    intercept_deg: float
    points: int

    def relative_to(self, expected_s: float) -> float:
        return self.slope_s / expected_s - 1.0


def fit_ramp_slopes(points: list[RampPoint]) -> dict[float, RampSlope]:
    """One slope per focal length, from the usable runs (at least 2 velocities each)."""
    by_focal: dict[float, list[tuple[float, float]]] = {}
    for p in points:
        if p.problems:
            continue
        # The stretches alternate: forward (+v) first, then back (-v).
        for i, error in enumerate(p.steady_errors_deg):
            velocity = p.velocity_dps if i % 2 == 0 else -p.velocity_dps
            by_focal.setdefault(p.focal_mm, []).append((velocity, error))
    slopes = {}
    for focal, pairs in sorted(by_focal.items()):
        v = np.array([a for a, _ in pairs])
        e = np.array([b for _, b in pairs])
        if len(set(np.abs(v))) < 2:
            continue
        basis = np.column_stack([v, np.ones_like(v)])
        (slope, intercept), *_ = np.linalg.lstsq(basis, e, rcond=None)
        dof = max(1, len(v) - 2)
        residual = e - basis @ np.array([slope, intercept])
        covariance = np.linalg.inv(basis.T @ basis) * float(residual @ residual) / dof
        slopes[focal] = RampSlope(focal_mm=focal, slope_s=float(slope),
                                  sigma_slope_s=float(math.sqrt(max(covariance[0, 0], 0.0))),
                                  intercept_deg=float(intercept), points=len(v))
    return slopes


# --- the plant path, from the head's commands ------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class PlantPathFit:
    """The actuation seen from the head's record alone: the increments it commanded and the
    pan angles it read back. The pan is modelled as the motor's response (T_A, K_A) to the
    increments, each held for its cycle, `delay_s` later: the command's way to the axis
    plus the encoder reading's way back. No visual error and no clock but the head's."""

    session: str
    delay_s: float
    T_A_s: float
    K_A: float
    residual_rms_deg: float  # of the detrended pan
    signal_rms_deg: float


PLANT_DETREND_S = 0.3  # a moving mean this long is taken off both, for the axis's drift
PLANT_MAX_DELAY_S = 0.02
# A plant path whose motor-and-delay model leaves more than this of the pan's motion
# unexplained is reported with a warning (virtual runs: 0.5 %; live ones here: 11-19 %).
PLANT_PATH_CLEAN = 0.05


def fit_plant_path(session: str, t_s: npt.ArrayLike, increment_deg: npt.ArrayLike,
                   pan_deg: npt.ArrayLike, *, guess: FixationModel) -> PlantPathFit:
    """Least-squares (delay, T_A, K_A) of the pan's response to the commanded increments.
    The record is put on a uniform grid at its median period (each increment held, as the
    world holds the last one it received, across any missed cycles)."""
    from scipy.optimize import least_squares
    from scipy.signal import lfilter

    t = np.asarray(t_s, dtype=np.float64)
    u_rec = np.asarray(increment_deg, dtype=np.float64)
    pan_rec = np.asarray(pan_deg, dtype=np.float64)
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1], dt)
    u = u_rec[np.searchsorted(t, grid, side="right") - 1]
    pan = np.interp(grid, t, pan_rec)
    width = max(3, round(PLANT_DETREND_S / dt) | 1)
    inner = slice(width, len(grid) - width)
    if inner.stop - inner.start < width:
        raise ValueError("the record is too short to identify the plant path")

    def detrended(y: FloatArray) -> FloatArray:
        return (y - np.convolve(y, np.ones(width) / width, mode="same"))[inner]

    measured = detrended(pan)

    def modelled(p: FloatArray) -> FloatArray:
        delay, T_A, K_A = p
        a = math.exp(-dt / T_A)
        drive = K_A * u
        v = lfilter([0.0, 1.0 - a], [1.0, -a], drive)  # the velocity at each grid time
        # the pan's, exact for u held (sim.motor.PanMotor.step, vectorized)
        step = drive * dt + (v - drive) * T_A * (1.0 - a)
        response = np.concatenate(([0.0], np.cumsum(step)[:-1]))
        return detrended(np.interp(grid - delay, grid, response))

    def residual(p: FloatArray) -> FloatArray:
        return modelled(p) - measured

    fits = [least_squares(residual, [d0, guess.T_A_s, guess.K_A],
                          bounds=([0.0, 1e-3, 1.0], [PLANT_MAX_DELAY_S, 1.0, 1e3]),
                          x_scale=[1e-3, 1e-3, 1.0], loss="soft_l1", f_scale=0.002)
            for d0 in (0.001, 0.004, 0.008)]  # the delay's cost has local minima a cycle apart
    best = min(fits, key=lambda f: float(f.cost))
    delay, T_A, K_A = (float(x) for x in best.x)
    return PlantPathFit(session=session, delay_s=delay, T_A_s=T_A, K_A=K_A,
                        residual_rms_deg=float(np.sqrt(np.mean(best.fun ** 2))),
                        signal_rms_deg=float(np.sqrt(np.mean(measured ** 2))))


def median_plant_path(fits: list[PlantPathFit]) -> PlantPathFit | None:
    """The runs' plant path in one: the median of each figure."""
    if not fits:
        return None
    return PlantPathFit(
        session=f"median of {len(fits)} runs",
        **{name: float(np.median([getattr(f, name) for f in fits]))
           for name in ("delay_s", "T_A_s", "K_A", "residual_rms_deg", "signal_rms_deg")})


# --- a campaign's identification -----------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class LawModel:
    """A control law other than the paper's P law, as identification needs it: its name,
    its model's fit to the usable sinusoid runs, and its steady ramp error per velocity
    for a plant (analysis/predictive.py law_model builds the predictive law's)."""

    name: str
    parameters: dict[str, float]  # the law's own parameters, as the runs had them
    fit: Callable[[Sequence[SinusoidPoint]], ModelFit]
    ramp_slope_s: Callable[[FixationModel], float]


@dataclass(frozen=True, slots=True, kw_only=True)
class Identification:
    """Everything identified from a set of runs, with what was left out and why. The runs
    ran under one control law, `law`: for the P law the paper's two fits; for another, its
    own model's fit (law_fit) and neither of the P law's, which do not describe its loop."""

    known: FixationModel  # K_V, K_C, T_V and the field rate the fits hold fixed
    loop: SampledLoop
    sinusoids: list[SinusoidPoint]
    ramps: list[RampPoint]
    paper_fit: ModelFit | None  # the paper's G(s), T_V fixed
    sampled_fit: ModelFit | None  # with the field-rate sampling and hold
    ramp_slopes: dict[float, RampSlope]
    warnings: list[str]
    plant: dict[str, float] | None = None  # the simulated plant's true constants, if known
    plant_paths: list[PlantPathFit] = dataclasses.field(default_factory=list)
    plant_path: PlantPathFit | None = None  # the runs' median (median_plant_path)
    law: str = "p"  # the control law the runs ran under
    law_parameters: dict[str, float] = dataclasses.field(default_factory=dict)  # (LawModel's)
    law_fit: ModelFit | None = None  # that law's own model fitted (form "law"); None for p
    law_ramp_slope_s: float | None = None  # its steady ramp error per velocity at the fit

    def used_sinusoids(self) -> list[SinusoidPoint]:
        return [p for p in self.sinusoids if not p.problems]

    @property
    def fit(self) -> ModelFit | None:
        """The fit of the runs' own law's model: the paper's G(s) for the P law."""
        return self.paper_fit if self.law == "p" else self.law_fit

    def model(self, source: str) -> FixationModel:
        """The identified model in the paper's form (what bounds and zoom use). Its
        discrete gain K is T over the mean ramp slope where P-law ramps were run, else the
        identified loop's own T K_C K_A (another law's ramps do not measure the P loop's)."""
        fit = self.fit
        if fit is None or not fit.converged:
            raise ValueError("no converged fit of G(s): nothing identified")
        field_s = 1.0 / self.known.field_rate_hz
        if self.ramp_slopes and self.law == "p":
            slope = float(np.mean([s.slope_s for s in self.ramp_slopes.values()]))
        else:
            slope = 1.0 / (self.known.K_C * fit.K_A)
        return msgspec.structs.replace(fit.model, source=source, discrete_gain=field_s / slope)

    def ramp_slope_expected_s(self) -> float:
        """T/K of the discrete model with K the identified loop's own gain per field,
        T K_C K_A (the axis moving K_A x increment per second): 1 / (K_C K_A). Another
        law's: its model's steady error per velocity (law_ramp_slope_s)."""
        if self.law_ramp_slope_s is not None:
            return self.law_ramp_slope_s
        k_a = self.paper_fit.K_A if self.paper_fit is not None else self.known.K_A
        return 1.0 / (self.known.K_C * k_a)


def identify(sinusoids: list[SinusoidPoint], ramps: list[RampPoint], known: FixationModel,
             loop: SampledLoop, *, plant: dict[str, float] | None = None,
             plant_paths: list[PlantPathFit] | None = None,
             law: LawModel | None = None) -> Identification:
    """Fit both models to the usable sinusoid runs (or, for runs under another `law`, that
    law's model alone) and a slope per focal length to the ramps. Runs with problems are
    left out, each with a warning naming its session."""
    runs: list[SinusoidPoint | RampPoint] = [*sinusoids, *ramps]
    warnings = [f"{p.session}: left out ({'; '.join(p.problems)})" for p in runs if p.problems]
    used = [p for p in sinusoids if not p.problems]
    paper = sampled = law_fit = None
    if len({round(p.freq_hz, 6) for p in used}) >= 3:
        f = [p.freq_hz for p in used]
        g = [p.gain for p in used]
        ph = [p.phase_deg for p in used]
        if law is None:
            paper = fit_g_of_s(f, g, ph, known)
            sampled = fit_g_of_s(f, g, ph, known, loop=loop, point_loops=[
                p.timing.loop if p.timing is not None else loop for p in used])
        else:
            law_fit = law.fit(used)
        for fit in (paper, sampled, law_fit):
            if fit is not None and not fit.converged:
                warnings.append(f"the {fit.form}-form fit did not converge ({fit.message}): "
                                "its numbers are not estimates")
    elif sinusoids:
        warnings.append(f"only {len(used)} usable sinusoid runs at distinct frequencies: "
                        "need 3 for a fit of G(s)")
    path = median_plant_path(plant_paths or [])
    if path is not None and path.residual_rms_deg > PLANT_PATH_CLEAN * path.signal_rms_deg:
        warnings.append(
            f"the plant path is not a clean motor and delay here (residual "
            f"{100 * path.residual_rms_deg / path.signal_rms_deg:.0f} % of the pan's motion: "
            "the loops' timing jitters), so its split between delay and T_A is uncertain")
    slopes = fit_ramp_slopes(ramps)
    for focal in sorted({p.focal_mm for p in ramps if not p.problems} - set(slopes)):
        warnings.append(f"{focal:g} mm: fewer than 2 usable velocities, no slope")
    law_slope = None
    if law is not None:  # at the fitted plant where there is one, else at the known
        law_slope = law.ramp_slope_s(law_fit.model if law_fit is not None and law_fit.converged
                                     else known)
    return Identification(known=known, loop=loop, sinusoids=sinusoids, ramps=ramps,
                          paper_fit=paper, sampled_fit=sampled, ramp_slopes=slopes,
                          warnings=warnings, plant=plant, plant_paths=plant_paths or [],
                          plant_path=path, law=law.name if law is not None else "p",
                          law_parameters=dict(law.parameters) if law is not None else {},
                          law_fit=law_fit, law_ramp_slope_s=law_slope)
