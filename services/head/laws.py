"""The head controller's control laws: pure, one call per cycle, no I/O.

- ProportionalLaw: the paper's u = K_C e (section 4.1).
- PredictiveLaw: the paper's closing remark ("predictive tracking ... can extend the
  performance limits"). It reconstructs the target as the paper's identification does,
  pan + error / K_V, with the pan taken from its own history `delay_s` before the error
  arrived (the error describes the middle of an exposure that long ago; an error that
  came later than the fastest recent one is put back by its lateness); an alpha-beta
  estimator follows that target's angle and velocity once per field; each cycle it
  extrapolates the angle to now (+ `lead_s`) and commands the rate
      v + K_P (target now - pan),
  the estimated velocity fed forward and the rest closed on the encoder, which is not
  delayed. The pan's own motion during the vision's delay is in the reconstruction, so the
  camera's delay drops out of the loop (a Smith predictor's idea) and only the estimator
  and the motor stand between the target and the pan. Its closed loop, margins and bounds
  are in analysis/predictive.py.

A law's output is the pan command: a position increment whose K_A x is the axis velocity
(protocol.messages.PanCommand).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

from protocol.config import ServiceConfig

# The pan history the reconstruction reads back into: comfortably more than any delay_s.
HISTORY_S = 0.5
# The errors' fastest transit is the smallest over this long: many fields, and short
# enough that the clocks' drift (at most a few hundred ppm) moves it by < 1 us.
LATENESS_WINDOW_S = 2.0


class ControlLaw(Protocol):
    name: str

    def command(self, now_s: float, pan_deg: float, error_deg: float,
                error_received_s: float, error_stamp_s: float | None = None) -> float:
        """The increment for this cycle, at `now_s` on the head's clock, from the newest
        pan reading and visual error (received at `error_received_s`: a new value of it is
        a new measurement; stamped `error_stamp_s` on the vision's clock)."""

    def reset(self) -> None:
        """Forget the target (the head stopped tracking)."""


@dataclass
class ProportionalLaw:
    K_C: float
    name: str = "p"

    def command(self, now_s: float, pan_deg: float, error_deg: float,
                error_received_s: float, error_stamp_s: float | None = None) -> float:
        return self.K_C * error_deg

    def reset(self) -> None:
        pass


class AlphaBeta:
    """An alpha-beta estimator of an angle and its velocity from measurements taken once a
    field: predict x + T v, correct by alpha (angle) and beta / T (velocity) times the
    residual. T counts whole fields between measurements (a dropped field is two), so the
    head's cycle quantizing the arrival times does not disturb the velocity. The first two
    measurements start it (the angle, then the difference)."""

    def __init__(self, *, alpha: float, beta: float, field_period_s: float) -> None:
        self.alpha, self.beta, self.field_period_s = alpha, beta, field_period_s
        self.reset()

    def reset(self) -> None:
        self.count = 0
        self.t_s = 0.0
        self.angle_deg = 0.0
        self.velocity_dps = 0.0

    def update(self, t_s: float, measured_deg: float) -> None:
        if self.count == 0:
            self.angle_deg = measured_deg
        else:
            fields = max(1, round((t_s - self.t_s) / self.field_period_s))
            dt_s = fields * self.field_period_s
            if self.count == 1:
                self.velocity_dps = (measured_deg - self.angle_deg) / dt_s
                self.angle_deg = measured_deg
            else:
                predicted = self.angle_deg + self.velocity_dps * dt_s
                residual = measured_deg - predicted
                self.angle_deg = predicted + self.alpha * residual
                self.velocity_dps += self.beta / dt_s * residual
        self.t_s = t_s
        self.count += 1

    def angle_at(self, t_s: float) -> float:
        return self.angle_deg + self.velocity_dps * (t_s - self.t_s)


class PanHistory:
    """The pan angles the head read, by the head's time, for HISTORY_S."""

    def __init__(self) -> None:
        self._t: deque[float] = deque()
        self._pan: deque[float] = deque()

    def add(self, t_s: float, pan_deg: float) -> None:
        self._t.append(t_s)
        self._pan.append(pan_deg)
        while self._t[0] < t_s - HISTORY_S:
            self._t.popleft()
            self._pan.popleft()

    def clear(self) -> None:
        self._t.clear()
        self._pan.clear()

    def at(self, t_s: float) -> float:
        """The pan at t_s, linear between readings (the oldest or newest outside them)."""
        t, pan = self._t, self._pan
        i = bisect.bisect_right(t, t_s)
        if i == 0:
            return pan[0]
        if i == len(t):
            return pan[-1]
        t0, t1 = t[i - 1], t[i]
        w = (t_s - t0) / (t1 - t0)
        return pan[i - 1] + w * (pan[i] - pan[i - 1])


class PredictiveLaw:
    """The predictive law (module text). `K_V` and `K_A` are what the head believes of the
    optics and the motor; `max_rate_dps` caps the commanded rate below the world's refusal."""

    name = "predictive"

    def __init__(self, *, alpha: float, beta: float, K_P_per_s: float, delay_s: float,
                 lead_s: float, K_V: float, K_A: float, field_period_s: float,
                 max_rate_dps: float = math.inf) -> None:
        self.K_P_per_s, self.delay_s, self.lead_s = K_P_per_s, delay_s, lead_s
        self.K_V, self.K_A, self.max_rate_dps = K_V, K_A, max_rate_dps
        self.estimator = AlphaBeta(alpha=alpha, beta=beta, field_period_s=field_period_s)
        self.history = PanHistory()
        self._received_s = -math.inf
        self._transits: deque[tuple[float, float]] = deque()  # (received, received - stamp)

    @classmethod
    def from_config(cls, config: ServiceConfig) -> PredictiveLaw:
        h = config.head
        return cls(alpha=h.alpha, beta=h.beta, K_P_per_s=h.K_P_per_s,
                   delay_s=h.predict_delay_s, lead_s=h.lead_s, K_V=config.model.K_V,
                   K_A=config.model.K_A, field_period_s=1.0 / config.world.field_rate_hz,
                   max_rate_dps=0.95 * config.world.max_pan_speed_dps)

    def target_deg(self, now_s: float) -> float:
        """The estimated target angle at now_s + lead_s."""
        return self.estimator.angle_at(now_s + self.lead_s)

    def command(self, now_s: float, pan_deg: float, error_deg: float,
                error_received_s: float, error_stamp_s: float | None = None) -> float:
        self.history.add(now_s, pan_deg)
        if error_received_s != self._received_s:
            self._received_s = error_received_s
            measured_s = error_received_s - self.delay_s - self._lateness_s(
                error_received_s, error_stamp_s)
            self.estimator.update(measured_s,
                                  self.history.at(measured_s) + error_deg / self.K_V)
        rate_dps = (self.estimator.velocity_dps
                    + self.K_P_per_s * (self.target_deg(now_s) - pan_deg))
        rate_dps = max(-self.max_rate_dps, min(self.max_rate_dps, rate_dps))
        return rate_dps / self.K_A

    def _lateness_s(self, received_s: float, stamp_s: float | None) -> float:
        """How much later than the fastest recent one this error reached the head: its
        transit (received on the head's clock less stamped on the vision's, the clocks'
        offset in both) above the smallest of the last LATENESS_WINDOW_S. The clocks
        disagree, but not in their difference from one field to the next; so a late
        message (a loaded machine's transports, the head's cycle) is still put at the
        time it describes, and the reconstruction takes the pan of that time."""
        if stamp_s is None:
            return 0.0
        transits = self._transits
        transits.append((received_s, received_s - stamp_s))
        while transits[0][0] < received_s - LATENESS_WINDOW_S:
            transits.popleft()
        return transits[-1][1] - min(transit for _, transit in transits)

    def reset(self) -> None:
        self.estimator.reset()
        self.history.clear()
        self._received_s = -math.inf


def law_from_config(config: ServiceConfig, name: str | None = None) -> ControlLaw:
    """The law `name` (None: the one `head.law` names) with the configuration's parameters."""
    if (name or config.head.law) == "predictive":
        return PredictiveLaw.from_config(config)
    return ProportionalLaw(config.head.K_C)
