"""The closed loop of the predictive law (services/head/laws.py PredictiveLaw), as a
sampled-data model: its frequency response, stability margins, bounds and export.

Sampled-data, not continuous, because the law itself is: an alpha-beta estimator updated
once per field (59.94 Hz) on the reconstructed target, whose estimate is extrapolated
between fields; a continuous model would leave out the estimator's own dynamics, which set
how fast it follows the target. Each sampler and hold is replaced by its fundamental (as
analysis.model.SampledLoop does for the P law; the aliased components are filtered by the
motor). With s = i w and z = e^(s T), T one field:

    measurement  m = pan(t - d) + e / K_V      = Vd theta + (e^(-s d_p) - Vd) pan
    estimator    x = Hx(z) m, v = Hv(z) m       (alpha-beta, posterior at the field)
    rate         r = (1 + K_P (d + lead)) v + K_P x, held per field, + K_P v tau (tau the
                 time since the field), - K_P pan_read
    motor        pan = (K_A / K_A_law) ZOH_c e^(-s d_cmd) / (s (T_A s + 1)) r

Vd is the vision path without K_V (the exposure's mean, its latency, the transport and the
head's pick-up), d_p the pan history's delay as the law reads it. When the law's delay d
equals the vision's, the reconstructed target is the target d ago whatever the pan does:
the loop through the camera is then open and only the fast local loop K_P on the encoder
is closed (a Smith predictor's property).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from analysis.bounds import RampBound, SinusoidBound, limit_deg
from analysis.identify import LawModel, ModelFit, SinusoidPoint, fit_g_of_s
from analysis.model import PADE_ORDER, SampledLoop, _hold, model_loop, pade_delay
from analysis.optics import fov_deg
from analysis.saturation import SinusoidMotorBound
from protocol.config import HeadConfig
from protocol.messages import FixationModel, Optics

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


@dataclass(frozen=True, slots=True, kw_only=True)
class Predictor:
    """The predictive law's parameters (protocol.config.HeadConfig holds the defaults and
    why)."""

    alpha: float
    beta: float
    K_P_per_s: float
    delay_s: float
    lead_s: float

    @classmethod
    def from_head(cls, head: HeadConfig) -> Predictor:
        return cls(alpha=head.alpha, beta=head.beta, K_P_per_s=head.K_P_per_s,
                   delay_s=head.predict_delay_s, lead_s=head.lead_s)


def estimator_response(alpha: float, beta: float, z: ComplexArray, period_s: float
                       ) -> tuple[ComplexArray, ComplexArray]:
    """(Hx, Hv): the alpha-beta filter's posterior angle and velocity (per s) per unit of
    the measured angle, at z. Predict x- = x + T v; r = m - x-; x = x- + alpha r,
    v = v + beta r / T."""
    q = 1.0 / z
    # [1 - (1 - a) q, -(1 - a) T q; (b / T) q, 1 - q + b q] [X; V] = [a; b / T] M
    a11 = 1.0 - (1.0 - alpha) * q
    a12 = -(1.0 - alpha) * period_s * q
    a21 = (beta / period_s) * q
    a22 = 1.0 - q + beta * q
    det = a11 * a22 - a12 * a21
    hx = (alpha * a22 - a12 * beta / period_s) / det
    hv = (a11 * beta / period_s - a21 * alpha) / det
    return np.asarray(hx, dtype=np.complex128), np.asarray(hv, dtype=np.complex128)


def _ramp_hold(s: ComplexArray, period_s: float) -> ComplexArray:
    """The fundamental of a value growing as tau over each period and reset: (1/T) integral
    of tau e^(-s tau) over [0, T)."""
    st = s * period_s
    return np.asarray((1.0 - np.exp(-st) * (1.0 + st)) / (s * st), dtype=np.complex128)


@dataclass(frozen=True, slots=True)
class Paths:
    """The loop's pieces at each frequency (see the module's text)."""

    s: ComplexArray
    vision: ComplexArray  # Vd: the true angular error -> the error at the head / K_V
    pan_seen: ComplexArray  # e^(-s d_p): the pan -> the pan the law takes from its history
    encoder: ComplexArray  # the pan -> the encoder reading the law compares with
    law: ComplexArray  # F: the measurement -> the commanded rate (the estimator and hold)
    motor: ComplexArray  # the commanded rate -> the pan


def paths(model: FixationModel, predictor: Predictor, loop: SampledLoop,
          freq_hz: npt.ArrayLike, plant: FixationModel | None = None) -> Paths:
    """The pieces of the loop; `model` is what the law believes (K_V, K_A), `plant` the
    motor it drives (default: the same)."""
    plant = plant or model
    s = np.asarray(2j * np.pi * np.asarray(freq_hz, dtype=np.float64), dtype=np.complex128)
    field_s = 1.0 / loop.field_rate_hz
    control_s = 1.0 / loop.control_rate_hz
    exposure_s = min(loop.exposure_s, field_s)
    # The head takes a new error up at its next cycle, on average half a cycle after it
    # arrives; the law puts it back by that lateness (against the fastest recent transit).
    pickup_s = control_s / 2
    vision = (_hold(s, exposure_s) * np.exp(-s * (loop.latency_s - exposure_s
                                                  + loop.vision_transport_s + pickup_s)))
    encoder = np.exp(-s * loop.plant_delay_s / 2)
    d_eff = predictor.delay_s + pickup_s  # the measurement's age when the law takes it up
    pan_seen = encoder * np.exp(-s * d_eff)
    z = np.exp(s * field_s)
    hx, hv = estimator_response(predictor.alpha, predictor.beta, z, field_s)
    k = predictor.K_P_per_s
    law = (((1.0 + k * (d_eff + predictor.lead_s)) * hv + k * hx) * _hold(s, field_s)
           + k * hv * _ramp_hold(s, field_s))
    motor = ((plant.K_A / model.K_A) * _hold(s, control_s) * np.exp(-s * loop.plant_delay_s / 2)
             / (s * (plant.T_A_s * s + 1.0)))
    return Paths(s, np.asarray(vision), np.asarray(pan_seen), np.asarray(encoder),
                 np.asarray(law), np.asarray(motor))


def closed_loop_response(model: FixationModel, predictor: Predictor, freq_hz: npt.ArrayLike,
                         loop: SampledLoop | None = None,
                         plant: FixationModel | None = None) -> ComplexArray:
    """The camera's response to the target, pan / theta, under the predictive law."""
    p = paths(model, predictor, loop or SampledLoop(), freq_hz, plant)
    k = predictor.K_P_per_s
    through = p.motor * p.law
    den = 1.0 - through * (p.pan_seen - p.vision) + p.motor * k * p.encoder
    return np.asarray(through * p.vision / den, dtype=np.complex128)


def reconstructed_response(model: FixationModel, predictor: Predictor,
                           freq_hz: npt.ArrayLike, T_V_s: float,
                           loop: SampledLoop | None = None,
                           plant: FixationModel | None = None) -> ComplexArray:
    """What the paper's method (analysis.identify.reconstruct_target: pan(t) +
    error(t + T_V) / K_V, from the head's record) measures on this loop: pan / that
    target. The error in the record is the vision path's, held for a field."""
    loop = loop or SampledLoop()
    g = closed_loop_response(model, predictor, freq_hz, loop, plant)
    p = paths(model, predictor, loop, freq_hz, plant)
    field_s = 1.0 / loop.field_rate_hz
    recorded = p.vision * _hold(p.s, field_s) * np.exp(p.s * T_V_s)
    return np.asarray(g / (g + recorded * (1.0 - g)), dtype=np.complex128)


def error_per_amplitude(model: FixationModel, predictor: Predictor, freq_hz: float,
                        loop: SampledLoop | None = None) -> float:
    """|1 - G(i w)|: the angular error per degree of a sinusoid's amplitude."""
    return float(np.abs(1.0 - closed_loop_response(model, predictor, freq_hz, loop)))


def ramp_error_per_velocity_s(model: FixationModel, predictor: Predictor,
                              loop: SampledLoop | None = None,
                              plant: FixationModel | None = None) -> float:
    """The steady-state error per unit target velocity: lim (1 - G(s)) / s as s -> 0
    (|.|: its sign says lag or lead; the bound needs the size)."""
    omega = 2 * np.pi * 1e-4
    g = closed_loop_response(model, predictor, omega / (2 * np.pi), loop, plant)
    return float(abs(((1.0 - g) / (1j * omega)).real))


def peak(model: FixationModel, predictor: Predictor, loop: SampledLoop | None = None,
         max_hz: float = 10.0) -> tuple[float, float]:
    """(frequency in Hz, gain in dB) of the largest |G| up to max_hz."""
    freq = np.linspace(0.01, max_hz, 4000)
    gain = np.abs(closed_loop_response(model, predictor, freq, loop))
    i = int(np.argmax(gain))
    return float(freq[i]), float(20 * np.log10(gain[i]))


# --- stability ------------------------------------------------------------------------------


def return_difference(model: FixationModel, predictor: Predictor, freq_hz: npt.ArrayLike,
                      loop: SampledLoop | None = None,
                      plant: FixationModel | None = None) -> ComplexArray:
    """1 + L(i w), the closed loop's denominator: its encirclements of 0 (Nyquist) decide
    stability, L being the open loop broken at the commanded rate."""
    p = paths(model, predictor, loop or SampledLoop(), freq_hz, plant)
    k = predictor.K_P_per_s
    return np.asarray(1.0 - p.motor * p.law * (p.pan_seen - p.vision)
                      + p.motor * k * p.encoder, dtype=np.complex128)


def stable(model: FixationModel, predictor: Predictor, loop: SampledLoop | None = None,
           plant: FixationModel | None = None) -> bool:
    """Nyquist: the open loop has one pole at 0 (the motor's integrator, indented to the
    right) and none in the right half plane (the estimator is stable for 0 < alpha,
    0 < beta, 2 alpha + beta < 4), so the loop is stable when 1 + L(i w) makes no net turn
    around 0 for w from 0+ to the field's Nyquist frequency, where the sampled loop
    folds, after the quarter turn the indentation adds."""
    loop = loop or SampledLoop()
    if not (0 < predictor.alpha and 0 < predictor.beta
            and 2 * predictor.alpha + predictor.beta < 4):
        return False
    freq = np.geomspace(1e-4, loop.field_rate_hz / 2, 40_000)
    d = return_difference(model, predictor, freq, loop, plant)
    turns = np.sum(np.diff(np.unwrap(np.angle(d)))) / (2 * np.pi)
    # As w runs 0+ -> inf the integrator's L ~ c / (i w) with c > 0 starts at -i inf: a
    # stable loop's 1 + L then turns by +1/4 (from -90 deg towards 0).
    return bool(abs(turns - 0.25) < 0.1 and np.all(np.abs(d) > 1e-9))


@dataclass(frozen=True, slots=True, kw_only=True)
class Margins:
    """The range of each gain over which the loop stays stable, the others at their values,
    and the gain peak."""

    K_P_per_s: tuple[float, float]
    alpha: tuple[float, float]
    beta: tuple[float, float]
    delay_s: tuple[float, float]  # the law's assumed delay
    peak_hz: float
    peak_db: float


def _stable_range(ok: Any, value: float, low: float, high: float) -> tuple[float, float]:
    """The interval around `value` (within [low, high]) where ok(x) holds, to 1 %."""

    def edge(good: float, bad: float) -> float:
        if ok(bad):
            return bad
        for _ in range(12):
            mid = (good + bad) / 2
            good, bad = (mid, bad) if ok(mid) else (good, mid)
        return good

    return edge(value, low), edge(value, high)


def margins(model: FixationModel, predictor: Predictor, loop: SampledLoop | None = None
            ) -> Margins:
    loop = loop or SampledLoop()

    def with_(name: str) -> Any:
        return lambda x: stable(model, replace(predictor, **{name: x}), loop)

    f, db = peak(model, predictor, loop)
    return Margins(K_P_per_s=_stable_range(with_("K_P_per_s"), predictor.K_P_per_s, 1e-3, 2000),
                   alpha=_stable_range(with_("alpha"), predictor.alpha, 1e-3, 1.999),
                   beta=_stable_range(with_("beta"), predictor.beta, 1e-4, 3.99),
                   delay_s=_stable_range(with_("delay_s"), predictor.delay_s, 0.0, 0.3),
                   peak_hz=f, peak_db=db)


# --- export ---------------------------------------------------------------------------------


def frequency_response_data(model: FixationModel, predictor: Predictor,
                            freq_hz: npt.ArrayLike, loop: SampledLoop | None = None) -> Any:
    """G(i w) as python-control's FrequencyResponseData (a sampled-data loop has no finite
    rational transfer function; margins and plots of python-control take this)."""
    import control

    f = np.asarray(freq_hz, dtype=np.float64)
    return control.frd(closed_loop_response(model, predictor, f, loop), 2 * np.pi * f)


def continuous_approximation(model: FixationModel, predictor: Predictor,
                             pade_order: int = PADE_ORDER) -> tuple[FloatArray, FloatArray]:
    """The loop with its once-per-field estimator replaced by the continuous alpha-beta
    filter it approximates (x' = v + (alpha / T)(m - x), v' = (beta / T^2)(m - x)) and the
    delays by Pade approximants: (num, den) of pan / theta, highest power first, for
    scipy.signal.TransferFunction or control.tf. Within a few % of the sampled-data model
    below 2 Hz; for design sketches, not for the bounds."""
    T = 1.0 / model.field_rate_hz
    a, b = predictor.alpha / T, predictor.beta / T**2
    # The filter: X = (a s + b) / (s^2 + a s + b) M, V = s X.
    fx_num, f_den = np.array([a, b]), np.array([1.0, a, b])
    k, lead = predictor.K_P_per_s, predictor.delay_s + predictor.lead_s
    # Rate from the measurement: ((1 + k lead) s + k) X.
    law_num = np.polymul([1.0 + k * lead, k], fx_num)
    vn, vd = pade_delay(model.T_V_s - 0.5 / model.field_rate_hz, pade_order)  # Vd
    motor_den = np.array([model.T_A_s, 1.0, 0.0])
    # pan / theta = law Vd / (motor_den f_den + k f_den - law (e^(-sd) - Vd)); d = Vd's
    # delay here, so the camera's path cancels: pan / theta = law Vd / ((motor_den + k) f_den)
    num = np.polymul(law_num, vn)
    den = np.polymul(np.polyadd(motor_den, [k]), np.polymul(f_den, vd))
    return np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)


def transfer_function(model: FixationModel, predictor: Predictor,
                      pade_order: int = PADE_ORDER) -> Any:
    """continuous_approximation as a scipy.signal.TransferFunction."""
    from scipy.signal import TransferFunction

    return TransferFunction(*continuous_approximation(model, predictor, pade_order))


# --- bounds ---------------------------------------------------------------------------------


def sinusoid_bound(model: FixationModel, predictor: Predictor, optics: Optics, *,
                   focal_mm: float, freq_hz: float, margin: float = 1.0,
                   loop: SampledLoop | None = None) -> SinusoidBound:
    """The largest amplitude at `freq_hz` whose error |1 - G| A stays within margin x FOV/2
    (analysis.bounds.sinusoid_bound's, for this law's G)."""
    g = complex(closed_loop_response(model, predictor, freq_hz, loop or model_loop(model)))
    per_amplitude = abs(1.0 - g)
    limit = limit_deg(focal_mm, optics, margin)
    return SinusoidBound(focal_mm=focal_mm, fov_deg=fov_deg(focal_mm, optics.sensor_width_mm),
                         limit_deg=limit, freq_hz=freq_hz, gain=abs(g),
                         phase_deg=math.degrees(math.atan2(g.imag, g.real)),
                         error_per_amplitude=per_amplitude,
                         max_amplitude_deg=limit / per_amplitude)


@functools.lru_cache(maxsize=64)  # a bounds or zoom query asks for it with the same loop
def velocity_step_error_s(model: FixationModel, predictor: Predictor,
                          loop: SampledLoop | None = None, *, duration_s: float = 1.5,
                          max_hz: float = 29.0) -> float:
    """The largest error per unit velocity after the target starts at a constant velocity
    from rest (a velocity step): the law leaves no steady error, so a ramp's error is this
    start, while the estimator has not yet seen the motion. From the step response of G,
    y(t) = (2 / pi) integral Re G(i w) sin(w t) / w dw (G causal) up to just below the
    field's Nyquist frequency, where the fundamental model ends; the error per velocity is
    the integral of 1 - y."""
    loop = loop or model_loop(model)
    # 0.06 rad/s apart: far finer than pi / duration_s, which the step response needs.
    w = np.linspace(1e-4, 2 * np.pi * max_hz, 3_000)
    g = closed_loop_response(model, predictor, w / (2 * np.pi), loop)
    t = np.linspace(0.0, duration_s, 301)
    y = np.asarray((2 / np.pi) * np.trapezoid(np.sin(np.outer(t, w)) / w * g.real, w, axis=1))
    per_velocity = np.concatenate([[0.0], np.cumsum((1.0 - (y[1:] + y[:-1]) / 2) * np.diff(t))])
    return float(np.max(per_velocity))


def ramp_bound(model: FixationModel, predictor: Predictor, optics: Optics, *,
               focal_mm: float, margin: float = 1.0,
               loop: SampledLoop | None = None) -> RampBound:
    """The largest constant velocity whose error stays within the limit. The steady error
    is all but zero: a ramp's largest error is where it turns back, a velocity step of 2 v
    from steady tracking (velocity_step_error_s). A step is the sharpest turn; an arm that
    decelerates over a few fields gives less, so this bound is conservative."""
    limit = limit_deg(focal_mm, optics, margin)
    return RampBound(focal_mm=focal_mm, fov_deg=fov_deg(focal_mm, optics.sensor_width_mm),
                     limit_deg=limit,
                     max_velocity_dps=limit / (2 * velocity_step_error_s(model, predictor,
                                                                         loop)))


def ramp_error_deg(model: FixationModel, predictor: Predictor, velocity_dps: float,
                   loop: SampledLoop | None = None) -> float:
    """The largest error of a ramp at this velocity, forward and back: at its turn (see
    ramp_bound)."""
    return 2 * abs(velocity_dps) * velocity_step_error_s(model, predictor, loop)


def sinusoid_error_deg(model: FixationModel, predictor: Predictor, freq_hz: float,
                       amplitude_deg: float, loop: SampledLoop | None = None) -> float:
    return abs(amplitude_deg) * error_per_amplitude(model, predictor, freq_hz,
                                                    loop or model_loop(model))


# --- the motor's limits ---------------------------------------------------------------------


def sinusoid_motor_bound(model: FixationModel, predictor: Predictor, freq_hz: float,
                         loop: SampledLoop | None = None) -> SinusoidMotorBound:
    """The largest sinusoid amplitude at `freq_hz` at which the pan motor stays within its
    limits under this law (analysis.saturation's bound, for the predictive law): from the
    loop's fundamental, the velocity commanded at the motor, pan s (T_A s + 1) / (the
    command's hold and delay), and the acceleration the lag asks for, that less the pan's
    velocity over T_A. The law's rate is smooth but for its once-a-field hold, whose steps
    (the fundamental leaves them out) make the lag ask for a little more acceleration: a
    bound from above, which the simulated onset meets at low frequencies (the velocity
    binds) and undercuts where the acceleration binds."""
    if not (math.isfinite(freq_hz) and freq_hz > 0):
        raise ValueError(f"freq_hz must be a positive number, not {freq_hz!r}")
    loop = loop or model_loop(model)
    g = closed_loop_response(model, predictor, freq_hz, loop)
    s = 2j * np.pi * freq_hz
    control_s = 1.0 / loop.control_rate_hz
    hold = _hold(np.asarray([s]), control_s)[0] * np.exp(-s * loop.plant_delay_s / 2)
    commanded = complex(g * s * (model.T_A_s * s + 1.0) / hold)
    acceleration = complex((commanded - s * g) / model.T_A_s)
    by_velocity = model.pan_max_velocity_dps / abs(commanded)
    by_acceleration = model.pan_max_acceleration_dps2 / abs(acceleration)
    amplitude_deg = min(by_velocity, by_acceleration)
    return SinusoidMotorBound(
        freq_hz=freq_hz, velocity_per_amplitude_per_s=abs(commanded),
        acceleration_per_amplitude_per_s2=abs(acceleration), max_amplitude_deg=amplitude_deg,
        binding="velocity" if by_velocity <= by_acceleration else "acceleration",
        share=0.0, first_limit_deg=amplitude_deg)


# --- identification -------------------------------------------------------------------------


def fit(points: Sequence[SinusoidPoint], known: FixationModel, predictor: Predictor,
        loop: SampledLoop) -> ModelFit:
    """The plant's T_A and K_A under this law (analysis.identify.fit_g_of_s, form "law"),
    from the gain and phase per run as the paper's reconstruction measures them
    (analysis.identify.measure_sinusoid: reconstructed_response here); `known` is what the
    law believes (K_V, K_A) and the T_V the reconstruction assumes."""
    used = [p for p in points if not p.problems]

    def measured(plant: FixationModel, freq_hz: FloatArray) -> ComplexArray:
        return reconstructed_response(known, predictor, freq_hz, known.T_V_s, loop, plant)

    def camera(plant: FixationModel, freq_hz: FloatArray) -> ComplexArray:
        return closed_loop_response(known, predictor, freq_hz, loop, plant)

    return fit_g_of_s([p.freq_hz for p in used], [p.gain for p in used],
                      [p.phase_deg for p in used], known, law=(measured, camera))


def law_model(known: FixationModel, predictor: Predictor, loop: SampledLoop) -> LawModel:
    """This law as analysis.identify.identify takes it: `fit` above, and its steady ramp
    error per velocity on a plant (the fitted one)."""
    return LawModel(
        name="predictive", parameters=asdict(predictor),
        fit=lambda points: fit(points, known, predictor, loop),
        ramp_slope_s=lambda plant: ramp_error_per_velocity_s(known, predictor, loop, plant))
