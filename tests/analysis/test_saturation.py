"""The pan motor's saturation bound (analysis/saturation.py): its onset against the motor
model itself (sim/motor.py) replaying the loop's commands, and against the simulated world:
virtual runs below the predicted amplitude spend under ONSET_SHARE of the motion at a motor
limit, and runs above it more (the world counts the steps)."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from analysis.saturation import (
    ONSET_SHARE,
    ramp_motor_bound_dps,
    sinusoid_commands,
    sinusoid_motor_bound,
)
from protocol.config import load_config
from protocol.messages import FixationModel
from services.validate import lab_loop
from services.virtual import VirtualLab
from sim.motor import MotorParams, PanMotor

CONFIG = load_config(None)
# What the sampled-data identification recovers: the world's own motor constants.
MODEL = msgspec.structs.replace(CONFIG.model, K_A=CONFIG.world.K_A, T_A_s=CONFIG.world.T_A_s)
LOOP = lab_loop(CONFIG)
CYCLES = 8


def limited_steps(amplitude_deg: float, freq_hz: float) -> tuple[int, int, int]:
    """The loop's commands at `amplitude_deg` replayed through the world's motor model from
    the loop's own state: the steps its velocity and its acceleration limit held it back,
    and the steps in all."""
    commanded, moving = sinusoid_commands(MODEL, freq_hz, LOOP)
    motor = PanMotor(MotorParams(T_A_s=MODEL.T_A_s, K_A=MODEL.K_A,
                                 max_velocity_dps=MODEL.pan_max_velocity_dps,
                                 max_acceleration_dps2=MODEL.pan_max_acceleration_dps2))
    motor.velocity_dps = amplitude_deg * float(moving[0])
    by_velocity = by_acceleration = 0
    for command in commanded * amplitude_deg:
        motor.step(command / MODEL.K_A, 1.0 / LOOP.control_rate_hz)
        by_velocity += motor.velocity_limited
        by_acceleration += motor.acceleration_limited
    return by_velocity, by_acceleration, len(commanded)


@pytest.mark.parametrize(("freq_hz", "binding"), [(1.0, "velocity"), (2.0, "acceleration"),
                                                  (3.0, "acceleration")])
def test_the_onset_is_where_the_motor_model_first_clips(freq_hz: float, binding: str) -> None:
    bound = sinusoid_motor_bound(MODEL, freq_hz, LOOP)
    assert bound.binding == binding
    # Below the first step at a limit the motor follows the loop exactly: no step clipped.
    assert limited_steps(0.999 * bound.first_limit_deg, freq_hz)[:2] == (0, 0)
    by_velocity, by_acceleration, steps = limited_steps(1.01 * bound.first_limit_deg, freq_hz)
    assert (by_velocity if binding == "velocity" else by_acceleration) > 0
    # At the bound, the binding limit holds about ONSET_SHARE of the steps (replayed open
    # loop, a clipped step leaves the motor further behind: a few more).
    by_velocity, by_acceleration, steps = limited_steps(bound.max_amplitude_deg, freq_hz)
    held = by_velocity if binding == "velocity" else by_acceleration
    assert ONSET_SHARE * 0.8 <= held / steps <= ONSET_SHARE * 3


def saturated_share(amplitude_deg: float, freq_hz: float) -> float:
    """The share of a sinusoid's motion in which a motor limit held the pan back."""
    lab = VirtualLab.started(CONFIG, arm_limit_scale=4.0)  # an arm that can drive it
    result = lab.run({"kind": "sinusoid", "amplitude_deg": repr(amplitude_deg),
                      "period_s": repr(1.0 / freq_hz), "cycles": str(CYCLES)},
                     focal_mm=24.5, folder=None, name="saturation")
    assert result.timing is not None and result.timing.pan_saturated_s is not None
    return result.timing.pan_saturated_s / (CYCLES / freq_hz)


@pytest.mark.parametrize("freq_hz", [1.0, 2.0])
def test_saturation_starts_where_the_bound_says(freq_hz: float) -> None:
    bound = sinusoid_motor_bound(MODEL, freq_hz, LOOP)
    assert saturated_share(0.9 * bound.max_amplitude_deg, freq_hz) < ONSET_SHARE
    assert saturated_share(1.1 * bound.max_amplitude_deg, freq_hz) > ONSET_SHARE


def test_the_bound_scales_as_the_limits_and_none_of_the_papers_motions_saturate() -> None:
    faster = msgspec.structs.replace(MODEL, pan_max_velocity_dps=120.0,
                                     pan_max_acceleration_dps2=1200.0)
    assert sinusoid_motor_bound(faster, 2.0).max_amplitude_deg == pytest.approx(
        2 * sinusoid_motor_bound(MODEL, 2.0).max_amplitude_deg)
    # Table 1 (amplitude, periods) and Table 2's fastest ramp stay within the limits.
    table1 = {5.0: (10, 9, 8, 7, 6, 5), 2.5: (4, 3, 2), 1.0: (1, 0.9, 0.8, 0.7, 0.6),
              0.5: (0.5, 0.4, 0.3)}
    for amplitude_deg, periods in table1.items():
        for period_s in periods:
            bound = sinusoid_motor_bound(MODEL, 1 / period_s)
            assert amplitude_deg < bound.first_limit_deg <= bound.max_amplitude_deg
    assert 32.0 < ramp_motor_bound_dps(FixationModel())


def test_the_commands_scale_with_nothing_but_the_loop() -> None:
    commanded, moving = sinusoid_commands(MODEL, 2.0, LOOP)
    assert commanded.shape == moving.shape and len(commanded) >= 4 * LOOP.control_rate_hz
    # A unit sinusoid at 2 Hz, near the resonance: the camera moves faster than the target.
    assert 2 * math.pi * 2.0 < np.abs(commanded).max() < 2 * 2 * math.pi * 2.0


def test_bad_parameters_are_refused() -> None:
    for freq_hz in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="freq_hz"):
            sinusoid_motor_bound(MODEL, freq_hz)
    with pytest.raises(ValueError, match="share"):
        sinusoid_motor_bound(MODEL, 2.0, share=1.0)
