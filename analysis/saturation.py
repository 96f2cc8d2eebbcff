"""The pan motor's saturation as a second bound (the paper's last paragraph: the motors are
"another nonlinear, saturating component whose influence on the system performance remains
to be examined").

The motor's velocity is capped (the commanded velocity K_A u is clipped) and so is its
acceleration (sim/motor.py). Below the amplitude at which either limit starts to hold the
pan back the loop is the linear one of the paper, and its bounds hold; beyond it the motor
lags more than the model says. This module finds that amplitude for the proportional law.

The boundary is where a limit holds the motor back for ONSET_SHARE of the motion (1 %), not
its very first step at a limit: a single step there is decided by the vision's scatter (the
matcher places a motion-blurred target to within about a tenth of its blur, and each field's
error is a step of the command), so it moves with the run's length and the world's seed. At
1 % the scatter shifts the simulated onset by a few per cent only.

For a ramp it is exact and linear: in steady state the camera moves at the target's
velocity v, the command asks for exactly v, and the lag for no acceleration, so the motor
bound is v <= max velocity (a faster target is lost however wide the field of view).

For a sinusoid it is a bound by simulation, because the loop is sampled: the visual error
reaches the controller once per field, so the command steps at each field and the lag asks
for a jump of acceleration K_A dU / T_A on top of the smooth w^2 |G| A. The time-domain loop
below is the one analysis.model.SampledLoop describes (the error averaged over each field's
exposure, published its latency after the exposure began, held, carried to the controller;
the command held for a control cycle and reaching the motor `plant_delay_s` later; the
motor's exact first-order step), run linear at unit amplitude to steady state. The
command's velocity and the lag's acceleration scale with the amplitude, so at amplitude A a
step is at a limit where A times its ratio to the limit exceeds 1: the boundary is 1 over
the ratio that 1 % of the steps exceed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from analysis.model import FloatArray, SampledLoop, model_loop
from protocol.messages import FixationModel

ONSET_SHARE = 0.01  # the boundary: a motor limit holds the pan back for 1 % of the motion
SETTLE_PERIODS = 4  # periods run before the steps are counted (the loop settles in < 0.5 s)
MIN_SETTLE_S = 2.0
MEASURED_PERIODS = 10  # the field steps slide against the period: several periods see them all
MIN_MEASURED_S = 4.0


@dataclass(frozen=True, slots=True, kw_only=True)
class SinusoidMotorBound:
    """Where the motor starts to saturate for a sinusoid at `freq_hz`: per degree of the
    target's amplitude, the peak commanded velocity and the peak acceleration the lag asks
    for; the amplitude at which a limit holds the motor back for `share` of the motion (and
    which limit that is), and the one at which it first reaches a limit at all."""

    freq_hz: float
    velocity_per_amplitude_per_s: float
    acceleration_per_amplitude_per_s2: float
    max_amplitude_deg: float
    binding: str  # "velocity" or "acceleration"
    share: float
    first_limit_deg: float  # the amplitude of the first step at a limit (share 0)


@functools.lru_cache(maxsize=256)
def sinusoid_motor_bound(model: FixationModel, freq_hz: float,
                         loop: SampledLoop | None = None,
                         share: float = ONSET_SHARE) -> SinusoidMotorBound:
    """The largest sinusoid amplitude at `freq_hz` at which a motor limit holds the pan back
    for less than `share` of the motion, under the proportional law (module docstring)."""
    if not (math.isfinite(freq_hz) and freq_hz > 0):
        raise ValueError(f"freq_hz must be a positive number, not {freq_hz!r}")
    if not 0.0 <= share < 1.0:
        raise ValueError(f"share must be in [0, 1), not {share!r}")
    commanded, moving = sinusoid_commands(model, freq_hz, loop or model_loop(model))
    velocity = np.abs(commanded)
    acceleration = np.abs(commanded - moving) / model.T_A_s  # what the lag asks for
    by_velocity = velocity / model.pan_max_velocity_dps  # each step's ratio to its limit
    by_acceleration = acceleration / model.pan_max_acceleration_dps2
    ratio = np.maximum(by_velocity, by_acceleration)
    at_share = float(np.quantile(ratio, 1.0 - share)) if share > 0 else float(ratio.max())
    amplitude_deg = 1.0 / at_share
    # The limit that holds more of the steps beyond the boundary binds.
    over_velocity = int(np.count_nonzero(by_velocity * amplitude_deg >= 1.0))
    over_acceleration = int(np.count_nonzero(by_acceleration * amplitude_deg >= 1.0))
    return SinusoidMotorBound(
        freq_hz=freq_hz, velocity_per_amplitude_per_s=float(velocity.max()),
        acceleration_per_amplitude_per_s2=float(acceleration.max()),
        max_amplitude_deg=amplitude_deg,
        binding="velocity" if over_velocity >= over_acceleration else "acceleration",
        share=share, first_limit_deg=1.0 / float(ratio.max()))


def ramp_motor_bound_dps(model: FixationModel) -> float:
    """The largest constant velocity the motor can follow: its velocity limit."""
    return model.pan_max_velocity_dps


def sinusoid_commands(model: FixationModel, freq_hz: float, loop: SampledLoop
                      ) -> tuple[FloatArray, FloatArray]:
    """The linear loop's steady state for a unit sinusoid at `freq_hz`, at each control step:
    the commanded velocity K_A u (deg/s) the motor holds over the step, and the motor's
    velocity as the step begins (deg/s)."""
    dt = 1.0 / loop.control_rate_hz
    field_s = 1.0 / loop.field_rate_hz
    exposure_s = min(loop.exposure_s, field_s)
    # A field's error moves the motor its latency after the exposure began, carried to the
    # controller and on to the motor.
    acts_s = loop.latency_s + loop.vision_transport_s + loop.plant_delay_s
    omega = 2.0 * math.pi * freq_hz
    period_s = 1.0 / freq_hz
    settle_s = max(SETTLE_PERIODS * period_s, MIN_SETTLE_S)
    end_s = settle_s + max(MEASURED_PERIODS * period_s, MIN_MEASURED_S)
    decay = math.exp(-dt / model.T_A_s)
    gain = model.K_A * model.K_C * model.K_V
    pan = velocity = 0.0
    held = 0.0  # the commanded velocity now
    pending: list[tuple[float, float]] = []  # (acts_s, commanded) of fields measured
    exposure_sum, exposure_n, field = 0.0, 0, 0
    commands: list[float] = []
    velocities: list[float] = []
    for n in range(int(end_s / dt) + 1):
        t = n * dt
        k = int(t // field_s)
        if k != field:  # field `field` has ended: its mean error is on its way
            pending.append((field * field_s + acts_s, gain * exposure_sum / max(exposure_n, 1)))
            exposure_sum, exposure_n, field = 0.0, 0, k
        if t - k * field_s <= exposure_s:
            exposure_sum += math.sin(omega * t) - pan
            exposure_n += 1
        while pending and pending[0][0] <= t:
            held = pending.pop(0)[1]
        if t >= settle_s:
            commands.append(held)
            velocities.append(velocity)
        pan += held * dt + (velocity - held) * model.T_A_s * (1.0 - decay)
        velocity = held + (velocity - held) * decay
    return np.asarray(commands, dtype=np.float64), np.asarray(velocities, dtype=np.float64)
