"""The pan axis's actuation, as the paper models it (section 4.1).

A command u (a position increment in degrees: the head controller's K_C x visual error)
drives the axis velocity through a first-order motor lag, and the velocity integrates into
the pan angle:
    T_A dv/dt = K_A u - v,    d(pan)/dt = v
The step is the exact solution for u held constant over dt (zero-order hold), so the model
is exact at any physics rate.

The motor saturates (the paper's closing remark: "another nonlinear, saturating component"):
its velocity never exceeds max_velocity_dps (the commanded velocity K_A u is clipped) and its
acceleration never exceeds max_acceleration_dps2 (while the lag asks for more, the velocity
ramps at the limit, then follows the lag). Both pieces are solved exactly, so a step is
still exact at any rate. The head's commands are what they are: the motor clips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True, kw_only=True)
class MotorParams:
    T_A_s: float = 0.025
    K_A: float = 55.0  # 1/s: deg/s of axis velocity per degree of commanded increment
    pan_limit_deg: float = 90.0  # hard stops of the pan axis
    max_velocity_dps: float = math.inf
    max_acceleration_dps2: float = math.inf

    def __post_init__(self) -> None:
        if not (self.T_A_s > 0 and self.K_A > 0 and self.pan_limit_deg > 0
                and self.max_velocity_dps > 0 and self.max_acceleration_dps2 > 0):
            raise ValueError("motor: T_A_s, K_A, pan_limit_deg and its limits must be positive")


class PanMotor:
    """State: pan angle (deg) and axis velocity (deg/s)."""

    def __init__(self, params: MotorParams, pan_deg: float = 0.0) -> None:
        self.params = params
        self.pan_deg = pan_deg
        self.velocity_dps = 0.0
        self.at_stop = False
        self.velocity_limited = False
        self.acceleration_limited = False

    def step(self, increment_deg: float, dt_s: float) -> float:
        """Advance by dt_s with the command held; returns the new pan angle. Sets
        `velocity_limited` / `acceleration_limited` when a limit held the axis back in it."""
        p = self.params
        wanted_dps = p.K_A * increment_deg
        target_dps = max(-p.max_velocity_dps, min(p.max_velocity_dps, wanted_dps))
        self.velocity_limited = target_dps != wanted_dps
        v0 = self.velocity_dps
        # The lag asks for (target - v) / T_A; beyond the limit the velocity ramps at it
        # until the lag asks for less (its demand only shrinks as v nears the target).
        gap = target_dps - v0
        beyond_deg_s = abs(gap) - p.max_acceleration_dps2 * p.T_A_s  # of gap, beyond the limit's
        ramp_s = min(dt_s, beyond_deg_s / p.max_acceleration_dps2) if beyond_deg_s > 0 else 0.0
        self.acceleration_limited = ramp_s > 0.0
        if ramp_s > 0.0:
            a = math.copysign(p.max_acceleration_dps2, gap)
            self.pan_deg += v0 * ramp_s + 0.5 * a * ramp_s * ramp_s
            v0 += a * ramp_s
        rest_s = dt_s - ramp_s
        if rest_s > 0.0:
            decay = math.exp(-rest_s / p.T_A_s)
            self.pan_deg += target_dps * rest_s + (v0 - target_dps) * p.T_A_s * (1.0 - decay)
            v0 = target_dps + (v0 - target_dps) * decay
        self.velocity_dps = v0
        self.at_stop = abs(self.pan_deg) >= p.pan_limit_deg
        if self.at_stop:  # the axis hits its mechanical stop
            self.pan_deg = math.copysign(p.pan_limit_deg, self.pan_deg)
            self.velocity_dps = 0.0
        return self.pan_deg
