"""The paper's two linear models of the fixating system.

Continuous (section 4.1):
    G(s) = K_V K_C K_A e^(-T_V s) / ( s (T_A s + 1) + K_V K_C K_A e^(-T_V s) )
Discrete, one field per sample (section 5.1):
    G(z) = K / (z^3 - z^2 + K)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from protocol.messages import FixationModel
from protocol.paper import PAPER

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


def loop_gain(model: FixationModel) -> float:
    """K_V K_C K_A, the continuous model's loop gain in 1/s."""
    return model.K_V * model.K_C * model.K_A


def closed_loop_response(model: FixationModel, freq_hz: npt.ArrayLike) -> ComplexArray:
    """G(i 2 pi f) of the continuous model, the camera's response to the target."""
    s = 2j * np.pi * np.asarray(freq_hz, dtype=np.float64)
    k = loop_gain(model)
    delayed = k * np.exp(-model.T_V_s * s)
    return np.asarray(delayed / (s * (model.T_A_s * s + 1.0) + delayed), dtype=np.complex128)


def gain_phase_deg(model: FixationModel, freq_hz: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """|G| and the phase of G in degrees (negative: the camera lags), unwrapped along freq_hz."""
    g = closed_loop_response(model, freq_hz)
    phase = np.unwrap(np.atleast_1d(np.angle(g)))
    return np.abs(g), np.degrees(phase).reshape(np.shape(g))


def low_frequency_delay_s(model: FixationModel) -> float:
    """The delay with which the system tracks slow motions: -d(phase)/d(omega) as omega -> 0.

    To first order G(s) = 1 - s / (K_V K_C K_A), so this is 1 / (K_V K_C K_A): 0.101 s with
    the paper's constants (the paper quotes ~87 ms, close to the discrete model's T/K = 83 ms).
    """
    omega = 2 * np.pi * 1e-4
    return float(-np.angle(closed_loop_response(model, omega / (2 * np.pi))) / omega)


def peak_hz(response: Callable[[FloatArray], ComplexArray], max_hz: float = 10.0) -> float:
    """The frequency of a response's gain peak, on a grid of 0.5 mHz up to max_hz."""
    freq = np.linspace(0.01, max_hz, 20_000)
    return float(freq[np.argmax(np.abs(response(freq)))])


def resonance_hz(model: FixationModel, max_hz: float = 10.0) -> float:
    """The frequency of the gain peak (the paper: about 2 Hz)."""
    return peak_hz(lambda freq: closed_loop_response(model, freq), max_hz)


# --- the discrete model ------------------------------------------------------------------


def field_period_s(model: FixationModel) -> float:
    """T, the sampling period of the discrete model (one video field)."""
    return 1.0 / model.field_rate_hz


def discrete_poles(gain: float) -> ComplexArray:
    """The roots of z^3 - z^2 + K."""
    return np.asarray(np.roots([1.0, -1.0, 0.0, gain]), dtype=np.complex128)


def discrete_discriminant(gain: float) -> float:
    """Discriminant of z^3 - z^2 + K: > 0 three distinct real roots, < 0 a complex pair.

    For a z^3 + b z^2 + c z + d it is 18abcd - 4b^3 d + b^2 c^2 - 4ac^3 - 27a^2 d^2.
    """
    a, b, c, d = 1.0, -1.0, 0.0, gain
    return 18 * a * b * c * d - 4 * b**3 * d + b**2 * c**2 - 4 * a * c**3 - 27 * a**2 * d**2


def critical_gain() -> float:
    """The largest K with three real poles (critically damped): 4/27."""
    from scipy.optimize import brentq  # (SciPy's import takes most of a second)

    return float(brentq(discrete_discriminant, 1e-3, 1.0, xtol=1e-15))


def stability_gain() -> float:
    """The largest K for which every pole lies inside the unit circle: (sqrt 5 - 1) / 2."""

    def margin(gain: float) -> float:
        return float(np.max(np.abs(discrete_poles(gain)))) - 1.0

    from scipy.optimize import brentq

    return float(brentq(margin, critical_gain(), 1.0, xtol=1e-15))


def discrete_response(model: FixationModel, freq_hz: npt.ArrayLike) -> ComplexArray:
    """G(z) at z = exp(i 2 pi f T)."""
    z = np.exp(2j * np.pi * np.asarray(freq_hz, dtype=np.float64) * field_period_s(model))
    k = model.discrete_gain
    return np.asarray(k / (z**3 - z**2 + k), dtype=np.complex128)


def ramp_error_per_velocity_s(model: FixationModel) -> float:
    """Steady-state visual error of the discrete model per unit target velocity: T / K."""
    return field_period_s(model) / model.discrete_gain


# --- the sampled-data model ----------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class SampledLoop:
    """How the lab really closes the loop, which the paper's continuous G(s) leaves out
    (its fit absorbed it). Vision path: the error is measured once per field as the mean
    over the exposure, published `latency_s` after the exposure began, held until the next
    field and carried to the controller (`vision_transport_s`). Plant path: the controller
    holds its command for one cycle (`control_rate_hz`); the command reaches the motor and
    the encoder reading the controller (`plant_delay_s`, both transports together)."""

    field_rate_hz: float = PAPER.field_rate_hz
    exposure_s: float = 1 / PAPER.field_rate_hz
    latency_s: float = PAPER.T_V_s
    vision_transport_s: float = 0.00025
    control_rate_hz: float = PAPER.encoder_rate_hz
    plant_delay_s: float = 0.0005


def model_loop(model: FixationModel) -> SampledLoop:
    """The loop's timing as `model` states it: its field rate, a whole field's exposure and
    its T_V as the vision's latency (the rest, transports, at SampledLoop's)."""
    return SampledLoop(field_rate_hz=model.field_rate_hz, exposure_s=1.0 / model.field_rate_hz,
                       latency_s=model.T_V_s)


def _hold(s: ComplexArray, period_s: float) -> ComplexArray:
    """A zero-order hold's fundamental response (unit DC gain): (1 - e^(-sT)) / (sT)."""
    return np.asarray((1.0 - np.exp(-s * period_s)) / (s * period_s), dtype=np.complex128)


def _paths(model: FixationModel, loop: SampledLoop, freq_hz: npt.ArrayLike
           ) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
    """(s, vision path: true angular error -> the error the controller holds, plant path:
    that error -> the pan angle as the controller reads it)."""
    s = np.asarray(2j * np.pi * np.asarray(freq_hz, dtype=np.float64), dtype=np.complex128)
    field_s = 1.0 / loop.field_rate_hz
    exposure_s = min(loop.exposure_s, field_s)
    # The exposure's mean is a box filter; its value is held from `latency` after the
    # exposure began (latency - exposure after the box's end) for one field.
    vision: ComplexArray = (model.K_V * _hold(s, exposure_s)
                            * np.exp(-s * (loop.latency_s - exposure_s)) * _hold(s, field_s)
                            * np.exp(-s * loop.vision_transport_s))
    plant: ComplexArray = (model.K_C * model.K_A * _hold(s, 1.0 / loop.control_rate_hz)
                           * np.exp(-s * loop.plant_delay_s) / (s * (model.T_A_s * s + 1.0)))
    return s, vision, plant


def sampled_closed_loop_response(model: FixationModel, loop: SampledLoop,
                                 freq_hz: npt.ArrayLike) -> ComplexArray:
    """The camera's response to the true target with the field-rate sampling and hold (the
    fundamental of each: the aliased components are filtered by the motor, < 0.5 %)."""
    _, vision, plant = _paths(model, loop, freq_hz)
    return np.asarray(vision * plant / (1.0 + vision * plant), dtype=np.complex128)


def reconstructed_response(model: FixationModel, loop: SampledLoop, freq_hz: npt.ArrayLike,
                           T_V_s: float) -> ComplexArray:
    """What the paper's method measures on such a system: the pan angle against the target
    reconstructed from the controller's record as pan(t) + error(t + T_V) / K_V.

    Both come from the record, and the pan is the plant's response to the recorded error
    (pan = P e), so the vision path cancels exactly:
        G_measured = K_V P e^(-T_V s) / (1 + K_V P e^(-T_V s))
    the paper's G(s) form with the true plant P and the assumed T_V, whatever the field
    rate, hold and real vision delay are. What biases a fit of the paper's G(s) to such data
    is the plant path's own sampling and delay, which P here includes."""
    s, _, plant = _paths(model, loop, freq_hz)
    seen = model.K_V * plant * np.exp(-s * T_V_s)
    return np.asarray(seen / (1.0 + seen), dtype=np.complex128)


# --- export ----------------------------------------------------------------------------------

PADE_ORDER = 6  # e^(-T_V s) as a (6, 6) Pade approximant: within 1e-6 of G up to 5 Hz


def pade_delay(delay_s: float, order: int = PADE_ORDER) -> tuple[FloatArray, FloatArray]:
    """Numerator and denominator (highest power first) of the (order, order) Pade
    approximant of e^(-delay s): N(s) = sum (-1)^k c_k (T s)^k, D(s) = sum c_k (T s)^k,
    c_k = (2n - k)! n! / ((2n)! k! (n - k)!)."""
    from math import factorial

    n = order
    c = np.array([factorial(2 * n - k) * factorial(n) / (factorial(2 * n) * factorial(k)
                                                        * factorial(n - k))
                  * delay_s**k for k in range(n + 1)])
    signs = np.array([(-1.0) ** k for k in range(n + 1)])
    return np.asarray((c * signs)[::-1]), np.asarray(c[::-1])


def transfer_function_coefficients(model: FixationModel, pade_order: int = PADE_ORDER
                                   ) -> tuple[FloatArray, FloatArray]:
    """G(s) as a rational function, the delay replaced by its Pade approximant:
    G = K N / (s (T_A s + 1) D + K N), K = K_V K_C K_A. (num, den), highest power first:
    what scipy.signal.TransferFunction and control.tf take."""
    n, d = pade_delay(model.T_V_s, pade_order)
    k = loop_gain(model)
    num = k * n
    den = np.polyadd(np.polymul([model.T_A_s, 1.0, 0.0], d), num)
    return np.asarray(num), np.asarray(den)


def transfer_function(model: FixationModel, pade_order: int = PADE_ORDER) -> Any:
    """G(s) as a scipy.signal.TransferFunction (see transfer_function_coefficients)."""
    from scipy.signal import TransferFunction

    return TransferFunction(*transfer_function_coefficients(model, pade_order))
