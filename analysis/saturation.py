"""The pan motor's saturation as a second bound (the paper's last paragraph: the motors are
"another nonlinear, saturating component whose influence on the system performance remains
to be examined").

The motor's velocity is capped (the commanded velocity K_A u is clipped) and so is its
acceleration (sim/motor.py). Below the first amplitude at which either limit is reached the
loop is the linear one of the paper, and its bounds hold; beyond it the motor lags more than
the model says. This module finds that amplitude for the proportional law.

For a ramp it is exact and linear: in steady state the camera moves at the target's
velocity v, the command asks for exactly v, and the lag for no acceleration, so the motor
bound is v <= max velocity (a faster target is lost however wide the field of view).

For a sinusoid it is a bound by simulation, because the loop is sampled: the visual error
reaches the controller once per field, so the command steps at each field and the lag asks
for a jump of acceleration K_A dU / T_A on top of the smooth w^2 |G| A. The time-domain loop
below is the one analysis.model.SampledLoop describes (the error averaged over each field's
exposure, published its latency after the exposure began, held; the command held for a
control cycle; the motor's exact first-order step), run linear at unit amplitude to steady
state: the command's velocity and the lag's acceleration scale with the amplitude, so the
limits divided by their peaks are where saturation starts.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from analysis.model import SampledLoop, model_loop
from protocol.messages import FixationModel

SETTLE_PERIODS = 4  # periods run before the peaks are taken (the loop settles in < 0.5 s)
MEASURED_PERIODS = 3
MIN_SETTLE_S = 2.0


@dataclass(frozen=True, slots=True, kw_only=True)
class SinusoidMotorBound:
    """Where the motor starts to saturate for a sinusoid at `freq_hz`: per degree of the
    target's amplitude, the peak commanded velocity and the peak acceleration the lag asks
    for, and the largest amplitude within both limits (and which one binds)."""

    freq_hz: float
    velocity_per_amplitude_per_s: float
    acceleration_per_amplitude_per_s2: float
    max_amplitude_deg: float
    binding: str  # "velocity" or "acceleration"


@functools.lru_cache(maxsize=256)
def sinusoid_motor_bound(model: FixationModel, freq_hz: float,
                         loop: SampledLoop | None = None) -> SinusoidMotorBound:
    """The largest sinusoid amplitude at `freq_hz` that the motor follows within its
    limits, under the proportional law (module docstring)."""
    if not (math.isfinite(freq_hz) and freq_hz > 0):
        raise ValueError(f"freq_hz must be a positive number, not {freq_hz!r}")
    loop = loop or model_loop(model)
    velocity, acceleration = _peaks_per_amplitude(model, loop, freq_hz)
    by_velocity = model.pan_max_velocity_dps / velocity
    by_acceleration = model.pan_max_acceleration_dps2 / acceleration
    return SinusoidMotorBound(
        freq_hz=freq_hz, velocity_per_amplitude_per_s=velocity,
        acceleration_per_amplitude_per_s2=acceleration,
        max_amplitude_deg=min(by_velocity, by_acceleration),
        binding="velocity" if by_velocity <= by_acceleration else "acceleration")


def ramp_motor_bound_dps(model: FixationModel) -> float:
    """The largest constant velocity the motor can follow: its velocity limit."""
    return model.pan_max_velocity_dps


def _peaks_per_amplitude(model: FixationModel, loop: SampledLoop, freq_hz: float
                         ) -> tuple[float, float]:
    """The peak |K_A u| (deg/s) and peak lag acceleration (deg/s^2) for a unit sinusoid."""
    dt = 1.0 / loop.control_rate_hz
    field_s = 1.0 / loop.field_rate_hz
    exposure_s = min(loop.exposure_s, field_s)
    arrives_s = loop.latency_s + loop.vision_transport_s  # after the exposure began
    omega = 2.0 * math.pi * freq_hz
    period_s = 1.0 / freq_hz
    settle_s = max(SETTLE_PERIODS * period_s, MIN_SETTLE_S)
    end_s = settle_s + MEASURED_PERIODS * period_s
    decay = math.exp(-dt / model.T_A_s)
    pan = velocity = 0.0
    held_error = 0.0
    pending: list[tuple[float, float]] = []  # (arrives_s, error) of fields measured
    exposure_sum, exposure_n, field = 0.0, 0, 0
    peak_velocity = peak_acceleration = 0.0
    steps = int(end_s / dt) + 1
    for n in range(steps):
        t = n * dt
        k = int(t // field_s)
        if k != field:  # field `field` has ended: its mean error is on its way
            pending.append((field * field_s + arrives_s,
                            model.K_V * exposure_sum / max(exposure_n, 1)))
            exposure_sum, exposure_n, field = 0.0, 0, k
        if t - k * field_s <= exposure_s:
            exposure_sum += math.sin(omega * t) - pan
            exposure_n += 1
        while pending and pending[0][0] <= t:
            held_error = pending.pop(0)[1]
        commanded = model.K_A * model.K_C * held_error  # deg/s the motor is asked for
        demand = (commanded - velocity) / model.T_A_s  # the lag's acceleration now
        if t >= settle_s:
            peak_velocity = max(peak_velocity, abs(commanded))
            peak_acceleration = max(peak_acceleration, abs(demand))
        pan += commanded * dt + (velocity - commanded) * model.T_A_s * (1.0 - decay)
        velocity = commanded + (velocity - commanded) * decay
    return peak_velocity, peak_acceleration
