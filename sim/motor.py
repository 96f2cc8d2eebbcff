"""The pan axis's actuation, as the paper models it (section 4.1).

A command u (a position increment in degrees: the head controller's K_C x visual error)
drives the axis velocity through a first-order motor lag, and the velocity integrates into
the pan angle:
    T_A dv/dt = K_A u - v,    d(pan)/dt = v
The step is the exact solution for u held constant over dt (zero-order hold), so the model
is exact at any physics rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True, kw_only=True)
class MotorParams:
    T_A_s: float = 0.025
    K_A: float = 55.0  # 1/s: deg/s of axis velocity per degree of commanded increment
    pan_limit_deg: float = 90.0  # hard stops of the pan axis

    def __post_init__(self) -> None:
        if not (self.T_A_s > 0 and self.K_A > 0 and self.pan_limit_deg > 0):
            raise ValueError("motor: T_A_s, K_A and pan_limit_deg must be positive")


class PanMotor:
    """State: pan angle (deg) and axis velocity (deg/s)."""

    def __init__(self, params: MotorParams, pan_deg: float = 0.0) -> None:
        self.params = params
        self.pan_deg = pan_deg
        self.velocity_dps = 0.0
        self.at_stop = False

    def step(self, increment_deg: float, dt_s: float) -> float:
        """Advance by dt_s with the command held; returns the new pan angle."""
        p = self.params
        target_dps = p.K_A * increment_deg
        decay = math.exp(-dt_s / p.T_A_s)
        v0 = self.velocity_dps
        self.pan_deg += target_dps * dt_s + (v0 - target_dps) * p.T_A_s * (1.0 - decay)
        self.velocity_dps = target_dps + (v0 - target_dps) * decay
        self.at_stop = abs(self.pan_deg) >= p.pan_limit_deg
        if self.at_stop:  # the axis hits its mechanical stop
            self.pan_deg = math.copysign(p.pan_limit_deg, self.pan_deg)
            self.velocity_dps = 0.0
        return self.pan_deg
