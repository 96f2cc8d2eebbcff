"""The pan motor's saturation bound (analysis/saturation.py) against the simulated world:
virtual runs just below the predicted amplitude never reach a motor limit, and runs just
above it spend a measurable share of the motion at one (the world counts the steps)."""

from __future__ import annotations

import math

import msgspec
import pytest

from analysis.saturation import ramp_motor_bound_dps, sinusoid_motor_bound
from protocol.config import load_config
from protocol.messages import FixationModel
from services.virtual import VirtualLab

CONFIG = load_config(None)
# What the sampled-data identification recovers: the world's own motor constants.
MODEL = msgspec.structs.replace(CONFIG.model, K_A=CONFIG.world.K_A, T_A_s=CONFIG.world.T_A_s)
CYCLES = 6


def saturated_fraction(amplitude_deg: float, freq_hz: float) -> float:
    """The share of a sinusoid's motion in which a motor limit held the pan back."""
    lab = VirtualLab.started(CONFIG, arm_limit_scale=4.0)  # an arm that can drive it
    result = lab.run({"kind": "sinusoid", "amplitude_deg": repr(amplitude_deg),
                      "period_s": repr(1.0 / freq_hz), "cycles": str(CYCLES)},
                     focal_mm=24.5, folder=None, name="saturation")
    assert result.timing is not None and result.timing.pan_saturated_s is not None
    return result.timing.pan_saturated_s / (CYCLES / freq_hz)


@pytest.mark.parametrize(("freq_hz", "binding"), [(1.0, "velocity"), (2.0, "acceleration")])
def test_saturation_starts_where_the_bound_says(freq_hz: float, binding: str) -> None:
    bound = sinusoid_motor_bound(MODEL, freq_hz)
    assert bound.binding == binding
    assert saturated_fraction(0.85 * bound.max_amplitude_deg, freq_hz) == 0.0
    assert saturated_fraction(1.15 * bound.max_amplitude_deg, freq_hz) > 0.01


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
            assert amplitude_deg < sinusoid_motor_bound(MODEL, 1 / period_s).max_amplitude_deg
    assert 32.0 < ramp_motor_bound_dps(FixationModel())


def test_a_bad_frequency_is_refused() -> None:
    for freq_hz in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="freq_hz"):
            sinusoid_motor_bound(MODEL, freq_hz)
