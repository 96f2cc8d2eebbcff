"""The zoom controller's pure core: the paper's section 6 done online.

"The zoom control can be done dynamically, responding to changes in the target motion and
assuring that the motion is always safely contained in the resulting field of view."

From the head's record it reconstructs the target as the paper does (the target at t is
the pan at t plus the visual error reported T_V later, over K_V; the error looked up in the
whole 565 Hz record, so that it is the one that had arrived by t + T_V, and only where it was
fresh: a record still holding an error vision did not replace in time, a field skipped or
late, says nothing of the target then), and over a sliding window
fits it with a sinusoid plus a constant velocity (least squares over a grid of frequencies
whose periods the window holds). The amplitude and velocity are then fitted again at that
frequency over the newest period only (the motion now, not the window's average). Under the
analysis model that motion gives a visual error of A |1 - G(w)| plus v T / K (both at once:
the sum bounds it); the longest focal length whose margin x FOV/2 holds that error
(analysis.bounds.recommend_zoom) is the goal. A span the fit does not explain (a ramp's
turn, a manoeuvre: R^2 < MIN_EXPLAINED) is predicted by the error it showed. A motion beyond
the pan motor's limits (analysis/saturation.py) is one the linear prediction does not
describe: the goal is then the widest focal length. The visual error actually seen over the
newest period is a floor on the prediction (the model can be wrong; the record cannot).

Growth is met before it arrives: the lens needs time to widen the field (`lead_s`: a
decision cycle, the vision's delay and the lens's slew across the margin's headroom), so
the error's envelope (|e| and |de/dt| / w together: a sinusoid's amplitude at every sample,
not only at its peaks) is extrapolated along its newest trend over that lead, and the
prediction is never below it. After the motion has grown past what was predicted (a
change), the controller keeps a tighter margin for a while (VIGILANT_S): a motion that has
just changed may change again.

It zooms out at once when the goal falls below the focal length in use (to the widest when
the head has lost the target), and in slowly when it rises: only after the goal has stayed
above for HOLD_IN_S, and by at most ZOOM_IN_LOG_PER_S of log focal length a second.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np

from analysis.bounds import NotTrackable, ramp_error_deg, recommend_zoom, sinusoid_error_deg
from analysis.identify import reconstruct_target
from analysis.optics import fov_deg
from analysis.saturation import ramp_motor_bound_dps, sinusoid_motor_bound
from protocol.config import WorldConfig
from protocol.keys import Keys
from protocol.messages import FixationModel, HeadRecord, Optics, ZoomControlStatus
from services.bus import Bus, Inbox, Sequences, messages
from services.params import QueryError, number, only
from services.recorder.core import CLIENT_GONE_GRACE_S, client_problem

WINDOW_S = 3.0  # the motion is estimated over this much of the record
MIN_WINDOW_S = 1.0  # ... and not before this much of it has come
MIN_SAMPLES = 30  # ... with at least this many fresh samples (half a second's)
# The amplitude, velocity and seen error are those of the newest period (at least this
# long): short enough that a step up or down shows within a second, long enough to hold a
# sinusoid's two peaks at 1 Hz.
MIN_RECENT_S = 1.0
# The fits and the error's envelope take the record thinned to a grid a little finer than
# the field period, so that each field's error is on it (at 1/60 s, the 565 Hz records put it
# 17.7 ms apart, and it skipped a field in 16; a field's error held on two of its records is
# taken once). The reconstruction looks each error up in the whole record (thinned first, an
# error was taken up to a sample older than t + T_V: the amplitude came out 8 % high in
# virtual time, 15 % live at 1.25 Hz, where the live error arrives a few ms later and less
# evenly).
SAMPLE_EVERY_S = 0.015
# A record whose visual error is older than this many field periods holds an error vision did
# not replace in time (a field skipped or late, the head's intake stalled: about 2 % of a
# loaded live lab's records, none in virtual time). It is left out of the reconstruction, the
# error seen and its envelope: the pan moved on while the error stood still, and when fields
# came again the error caught up in one step, which the envelope took for growth (a live
# 4 deg, 0.5 Hz run zoomed out from 94 to 37 mm at a 94 ms stall, the motion unchanged).
STALE_FIELDS = 1.5
# The sinusoid fit's grid: a period the window holds at least once (a slower sinusoid is,
# within the window, a ramp: fitting one with both is ill-posed: huge opposite terms).
FREQUENCIES_HZ = np.geomspace(1.0 / WINDOW_S, 5.0, 60)
# A fit that explains less of the window's motion than this (a ramp's turn, a manoeuvre) does
# not predict it: the error seen stands in for the prediction.
MIN_EXPLAINED = 0.98
# The error's envelope trend: a line through the envelope's newest half period (at least
# TREND_S: 18 field-rate samples), over which the envelope's own ripple (the held, sampled
# error is not a pure sinusoid: it ripples at twice the frequency) averages out; the
# envelope's derivative taken over +-DERIVATIVE_SAMPLES (+-50 ms: across three fields, so
# one field's step is not a spike).
TREND_S = 0.3
DERIVATIVE_SAMPLES = 3
UNEVEN = 0.5  # errors more than this far from their median spacing (relative) came unevenly
# A change: the motion outgrew what was predicted. Either the error's envelope is past half
# the headroom the margin left at the zoom in use (0.85 x FOV/2 for a 0.7 margin: more than a
# model's error or the envelope's ripple, a few per cent, and more than a growth the lead
# met), or the error seen in the newest period is SEEN_GROWTH times the smallest prediction
# of the last GROWTH_SPAN_S (longer than a turn's transient, 0.25 s: a growth is taken whole,
# not decision by decision) and past CHANGE_FLOOR of margin x FOV/2 at the lens's longest
# focal length (a growth to less is safe at any focal length: a manoeuvre's wandering, a slow
# ramp's turns). The second shows a change while the lens is at its longest, far inside the
# margin: live, a ramp turning 1.25-1.3x faster showed 1.70-1.77x the error it had before
# the turn, one turning at the same speed 1.33x (virtual 1.28x: the loop's overshoot), one
# turning slower 1.09-1.16x; 1.5x tells the first from the others. The error seen, not the
# envelope: the envelope of a slow sinusoid whose frequency is moving (a chirp's) jumps by
# 20 % from one decision to the next. The margin is then multiplied by VIGILANT_FACTOR for
# VIGILANT_S: 0.6 x 0.7 = 0.42 covers a motion that grows 2.4x at once (a ramp's velocity
# doubling at a turn, with the loop's overshoot), one that was just seen changing. 5 s: a few
# of a plan's legs or steps.
SEEN_GROWTH = 1.5
GROWTH_SPAN_S = 0.5
CHANGE_FLOOR = 0.75
VIGILANT_FACTOR = 0.6
VIGILANT_S = 5.0
# In slowly: the goal must stay above the focal length in use for HOLD_IN_S (five decisions:
# one cycle's high goal is noise), then the lens narrows by at most ZOOM_IN_LOG_PER_S of log
# focal length a second: within the lead (~0.3 s at the default lens and margin) the field
# narrows by at most e^(0.5 x 0.3) = 16 %, less than the 30 % headroom a 0.7 margin leaves.
HOLD_IN_S = 0.5
ZOOM_IN_LOG_PER_S = 0.5
MIN_CHANGE = 0.01  # a goal within 1 % of the focal length in use changes nothing
DEFAULT_MARGIN = 0.7
CYCLE_S = 0.1  # the controller decides ten times a second
# How long a zoom command waits for the head's answer: a head answers in milliseconds; one
# that has not in five decisions is not carrying them out (the decisions go on meanwhile:
# the controller's lock is not held while it waits).
ZOOM_ANSWER_S = 0.5
LOST_AFTER_S = 0.1  # the head's record not tracking for this long: the target is lost
# The lens's time across its whole range when the configuration does not say (the world's
# default, [world] zoom_range_s).
DEFAULT_ZOOM_RANGE_S = WorldConfig().zoom_range_s


@dataclass(frozen=True, slots=True)
class MotionEstimate:
    """The target motion over the window: a sinusoid (amplitude, frequency) on top of a
    constant velocity, and the largest visual error the record saw."""

    amplitude_deg: float
    freq_hz: float
    velocity_dps: float
    seen_error_deg: float
    explained: float = 1.0  # the share of the target's variance the fit explains (R^2)


def estimate_motion(t_s: np.ndarray, target_deg: np.ndarray, seen_error_deg: float, *,
                    frequencies_hz: Sequence[float] | np.ndarray = FREQUENCIES_HZ
                    ) -> MotionEstimate:
    """Least squares of target = a sin(wt) + b cos(wt) + v t + c over `frequencies_hz`:
    the frequency with the smallest residual, its amplitude and the velocity."""
    t = t_s - t_s[0]
    best: tuple[float, float, float, float] | None = None  # (residual, A, f, v)
    ones = np.ones_like(t)
    for freq_hz in frequencies_hz:
        w = 2.0 * math.pi * freq_hz
        basis = np.column_stack((np.sin(w * t), np.cos(w * t), t, ones))
        coef, residual, _, _ = np.linalg.lstsq(basis, target_deg, rcond=None)
        r = float(residual[0]) if residual.size else float(
            np.sum((basis @ coef - target_deg) ** 2))
        if best is None or r < best[0]:
            best = (r, float(math.hypot(coef[0], coef[1])), float(freq_hz), float(coef[2]))
    assert best is not None
    spread = float(np.sum((target_deg - np.mean(target_deg)) ** 2))
    return MotionEstimate(amplitude_deg=best[1], freq_hz=best[2], velocity_dps=best[3],
                          seen_error_deg=seen_error_deg,
                          explained=1.0 - best[0] / spread if spread > 0 else 1.0)


@dataclass(frozen=True, slots=True)
class RecordView:
    """What the estimate reads of the record's window: the reconstructed target on the
    thinned grid (its exposure times), and the fresh visual errors over K_V there, each at
    when it arrived (the record's time less the error's age: held over a field, an error
    dated by the records that held it rippled its envelope by +-8 % at 1.25 Hz)."""

    target_t_s: np.ndarray
    target_deg: np.ndarray
    error_t_s: np.ndarray
    error_deg: np.ndarray


class RecordWindow:
    """The head's record over the newest WINDOW_S, as the estimate takes it: every tracking
    record (its stamps increasing), each marked fresh or stale (STALE_FIELDS) and whether it
    is on the thinned grid (SAMPLE_EVERY_S apart)."""

    def __init__(self, field_rate_hz: float) -> None:
        self.stale_after_s = STALE_FIELDS / field_rate_hz
        # (t, pan, error, when the error arrived, kept)
        self._rows: deque[tuple[float, float, float, float, bool]] = deque()
        self._kept_s = -math.inf  # the newest thinned record's stamp

    def clear(self) -> None:
        self._rows.clear()
        self._kept_s = -math.inf

    def add(self, record: HeadRecord) -> None:
        """One record (left out when not tracking, or not after the newest)."""
        if not record.tracking or (self._rows and record.stamp_s <= self._rows[-1][0]):
            return
        kept = record.stamp_s - self._kept_s >= SAMPLE_EVERY_S
        if kept:
            self._kept_s = record.stamp_s
        fresh = record.visual_error_age_s <= self.stale_after_s
        self._rows.append((record.stamp_s, record.pan_deg,
                           record.visual_error_deg if fresh else math.nan,
                           record.stamp_s - record.visual_error_age_s, kept))
        # (on the head's clock, which the record is stamped on: not this service's)
        while self._rows[0][0] < record.stamp_s - WINDOW_S:
            self._rows.popleft()

    @property
    def span_s(self) -> float:
        return self._rows[-1][0] - self._rows[0][0] if self._rows else 0.0

    def view(self, model: FixationModel) -> RecordView:
        """The paper's reconstruction (analysis.identify, as the identification makes it,
        over the whole record), then the thinned grid; stale errors left out."""
        t, pan, error, arrived, kept = (np.array(column)
                                        for column in zip(*self._rows, strict=True))
        kept = kept.astype(bool)
        # (a stale error is NaN, and so is the target it would have reconstructed)
        exposure_t, target = reconstruct_target(t, pan, error, model.T_V_s, model.K_V)
        use = kept[:len(exposure_t)] & np.isfinite(target)  # (its times are t's first ones)
        seen = np.flatnonzero(kept & np.isfinite(error))
        # (each error once: two thinned records can hold the same one)
        seen = seen[np.r_[True, np.diff(arrived[seen]) > 0]] if len(seen) else seen
        return RecordView(exposure_t[use], target[use], arrived[seen],
                          error[seen] / model.K_V)


def predicted_error_deg(model: FixationModel, motion: MotionEstimate) -> float:
    """The visual error the model predicts for the motion, never less than the one seen;
    infinite for a motion beyond the motor's limits (no focal length is then safe)."""
    motor = sinusoid_motor_bound(model, motion.freq_hz)
    if (motion.amplitude_deg > motor.max_amplitude_deg
            or abs(motion.velocity_dps) > ramp_motor_bound_dps(model)):
        return math.inf
    if motion.explained < MIN_EXPLAINED:  # neither a sinusoid nor a ramp: what was seen
        return motion.seen_error_deg
    error = (sinusoid_error_deg(model, motion.freq_hz, motion.amplitude_deg)
             + ramp_error_deg(model, motion.velocity_dps))
    return max(error, motion.seen_error_deg)


def envelope_trend(t_s: np.ndarray, error_deg: np.ndarray, freq_hz: float | None
                   ) -> tuple[float, float]:
    """The error's envelope at the newest sample it can be taken at, and its slope (deg/s,
    a line through the newest TREND_S). The envelope is sqrt(e^2 + (de/dt / w)^2), a
    sinusoid's amplitude at every sample where the errors came evenly (UNEVEN); with no
    sinusoid (`freq_hz` None) it is |e|."""
    k = DERIVATIVE_SAMPLES
    if len(t_s) < 2 * k + 2:
        return (float(np.abs(error_deg[-1])) if len(error_deg) else 0.0), 0.0
    e = error_deg[k:-k]
    t = t_s[k:-k]
    if freq_hz is None:
        envelope = np.abs(e)
    else:
        rate = (error_deg[2 * k:] - error_deg[:-2 * k]) / (t_s[2 * k:] - t_s[:-2 * k])
        envelope = np.hypot(e, rate / (2.0 * math.pi * freq_hz))
        # Only where the errors came evenly: a derivative across a gap (fields skipped or
        # late) or a catch-up (the errors held back then arriving closer than a field apart)
        # is not the error's own (after a 94 ms stall live, 1.2 of the amplitude).
        spacing = np.diff(t_s)
        uneven = np.abs(spacing / np.median(spacing) - 1.0) > UNEVEN
        even = np.convolve(uneven, np.ones(2 * k), mode="valid") == 0
        if not even.any():
            return float(np.abs(error_deg[-1])), 0.0
        t, envelope = t[even], envelope[even]
    newest = t >= t[-1] - (TREND_S if freq_hz is None else max(TREND_S, 0.5 / freq_hz))
    if np.count_nonzero(newest) < 4:
        return float(envelope[-1]), 0.0
    slope = float(np.polyfit(t[newest] - t[-1], envelope[newest], 1)[0])
    return float(envelope[-1]), slope


def lead_s(model: FixationModel, optics: Optics, margin: float, zoom_range_s: float) -> float:
    """How far ahead growth must be met: a decision cycle, the vision's delay (the error
    seen is that old), and the lens's time to widen the field by the margin's headroom
    (1/margin), at its constant rate of log focal length."""
    log_per_s = math.log(optics.focal_max_mm / optics.focal_min_mm) / zoom_range_s
    return CYCLE_S + model.T_V_s + math.log(1.0 / margin) / log_per_s


def goal_focal_mm(optics: Optics, error_deg: float, margin: float) -> float:
    """The longest focal length whose margin x FOV/2 holds `error_deg` (the widest when
    none does)."""
    if not math.isfinite(error_deg):
        return optics.focal_min_mm
    try:
        return recommend_zoom(optics, predicted_error_deg=error_deg, margin=margin).focal_mm
    except NotTrackable:
        return optics.focal_min_mm


@dataclass
class ZoomPolicy:
    """Out at once, in slowly (module docstring)."""

    optics: Optics
    margin: float = DEFAULT_MARGIN
    _above_since_s: float | None = None
    _vigilant_until_s: float = -math.inf

    def changed(self, now_s: float) -> None:
        """The motion has grown past what was predicted: a tighter margin for VIGILANT_S."""
        self._vigilant_until_s = now_s + VIGILANT_S

    def margin_at(self, now_s: float) -> float:
        """The margin in force now (tighter for a while after a change)."""
        return self.margin * (VIGILANT_FACTOR if now_s < self._vigilant_until_s else 1.0)

    def next_focal_mm(self, goal_mm: float, current_mm: float, now_s: float,
                      elapsed_s: float) -> float | None:
        """The focal length to command now (None: keep the one in use)."""
        if goal_mm < current_mm * (1 - MIN_CHANGE):
            self._above_since_s = None
            return goal_mm
        if goal_mm <= current_mm * (1 + MIN_CHANGE):
            self._above_since_s = None
            return None
        if self._above_since_s is None:
            self._above_since_s = now_s
        if now_s - self._above_since_s < HOLD_IN_S:
            return None
        return min(goal_mm, current_mm * math.exp(ZOOM_IN_LOG_PER_S * elapsed_s),
                   self.optics.focal_max_mm)


class ZoomLoop:
    """The zoom controller over a Bus, the same in both engines: it takes the head's
    record, and while a run has asked for it (`zoom/auto?margin=M`, `zoom/auto?off=1`)
    `cycle(now_s)` every CYCLE_S estimates the motion and zooms through head/zoom. It
    publishes what it decided on zoom/status, with the zooms the head refused or did not
    answer (`failed`, and the newest's reason), which `said` also hears."""

    def __init__(self, bus: Bus, keys: Keys, model: FixationModel, optics: Optics,
                 focal_mm: float, *, lock: AbstractContextManager[Any] | None = None,
                 zoom_range_s: float = DEFAULT_ZOOM_RANGE_S,
                 said: Callable[[str], None] | None = None) -> None:
        self.bus, self.keys, self.model, self.optics = bus, keys, model, optics
        self.zoom_range_s = zoom_range_s  # the lens's time across its range (its slew)
        # (live: queries come on Zenoh's threads while the loop's thread cycles; the lock is
        # not held while a zoom waits for the head)
        self._lock = lock or nullcontext()
        self._said = said
        self.focal_mm = focal_mm  # what it last commanded (or the lab's start)
        self._seq = Sequences()
        # The head's record (565 Hz) is taken from the first time a run asks on: a lab
        # that never zooms automatically pays nothing for the controller.
        self._records: Inbox[HeadRecord] | None = None
        self._window = RecordWindow(model.field_rate_hz)
        self._longest_half_fov_deg = fov_deg(optics.focal_max_mm, optics.sensor_width_mm) / 2
        self.policy: ZoomPolicy | None = None  # None: idle
        self._last_cycle_s: float | None = None
        self.zooms = 0
        self.failed = 0  # zooms the head refused or did not answer, since zoom/auto
        self.failure: str | None = None  # the newest one's reason
        self._asked = 0  # zoom/auto queries so far: a zoom answered after one is not this run's
        # The newest record's stamp, and the newest tracking one's (None: none since asked).
        self._newest_s: float | None = None
        self._tracking_s: float | None = None
        self.estimate: MotionEstimate | None = None
        # The decisions' predictions over the newest GROWTH_SPAN_S: (when, error predicted).
        self._predictions: deque[tuple[float, float]] = deque()
        self._hold_s = 0.0  # asked for with zoom/auto: counted from the next cycle
        self._hold_until_s: float | None = None  # on this service's clock
        # The client that asked (its recorder/client token): when it goes, so does the
        # policy, so a run killed mid-way leaves no controller zooming the next run's lens.
        self._client: str | None = None
        self._client_here = True  # its token, as the liveliness watch last said
        self._client_gone_s: float | None = None  # since when (the cycles' clock)
        bus.answer(keys.zoom_auto, self._auto_query)
        bus.watch_liveliness(keys.recorder_client_all, self._on_client)

    def _on_client(self, key: str, alive: bool) -> None:
        with self._lock:
            if self._client is not None and key == self.keys.recorder_client(self._client):
                self._client_here = alive  # (back: it was a link that went, not the client)

    def _auto_query(self, params: Mapping[str, str]) -> ZoomControlStatus:
        with self._lock:
            return self._auto(params)

    def _auto(self, params: Mapping[str, str]) -> ZoomControlStatus:
        only(params, ("margin", "off", "focal_mm", "hold_s", "client"))
        self._asked += 1
        if "off" in params:
            self.policy = None
            self._client = None
        else:
            client = params.get("client")
            problem = None if client is None else client_problem(client, self.keys,
                                                                  self.bus.is_alive)
            if problem is not None:
                raise QueryError(problem, parameter="client")
            margin = (number(params, "margin", allowed="(0, 1]", within=(0.0, 1.0))
                      if "margin" in params else DEFAULT_MARGIN)
            if "focal_mm" in params:  # the focal length the run starts at
                focal_mm = number(params, "focal_mm", allowed=self.optics.lens_range,
                                  within=(-math.inf, math.inf))
                lens = self.optics.lens_problem(focal_mm)  # (the one focal-range check)
                if lens is not None:
                    raise QueryError(f"focal_mm: {lens}", parameter="focal_mm",
                                     allowed=self.optics.lens_range)
                self.focal_mm = focal_mm
            # Held at the start's focal length (the record not taken) this long first: the
            # robot's move to its start point is not the motion the zoom is for.
            self._hold_s = (number(params, "hold_s", allowed="0-3600 s",
                                   within=(0.0, 3600.0), low_inclusive=True)
                            if "hold_s" in params else 0.0)
            self._hold_until_s = None
            self.policy = ZoomPolicy(self.optics, margin)
            self._client, self._client_here, self._client_gone_s = client, True, None
            if self._records is None:
                self._records = self.bus.take(self.keys.head_record, HeadRecord)
            self._window.clear()
            self.estimate = None
            self._predictions.clear()
            self._newest_s = self._tracking_s = None
            self.failed, self.failure = 0, None
        return self.status(self._last_cycle_s or 0.0)

    def status(self, now_s: float, goal_mm: float | None = None) -> ZoomControlStatus:
        e = self.estimate
        return ZoomControlStatus(
            stamp_s=now_s, seq=self._seq.next(self.keys.zoom_status),
            active=self.policy is not None,
            margin=self.policy.margin if self.policy is not None else 0.0,
            focal_mm=self.focal_mm, goal_focal_mm=goal_mm, zooms=self.zooms,
            amplitude_deg=e.amplitude_deg if e else None, freq_hz=e.freq_hz if e else None,
            velocity_dps=e.velocity_dps if e else None,
            seen_error_deg=e.seen_error_deg if e else None, failed=self.failed,
            failure=self.failure)

    def cycle(self, now_s: float) -> None:
        """Take the record that came, and (when active) decide and zoom: the decision under
        the lock, the zoom's wait for the head outside it (zoom/auto is answered meanwhile)."""
        with self._lock:
            decided = self._cycle(now_s)
            asked = self._asked
        if decided is None:
            return
        goal, focal = decided
        problem = None
        try:
            self.bus.ask(self.keys.head_zoom, {"focal_mm": repr(focal)},
                         timeout_s=ZOOM_ANSWER_S)
        except QueryError as exc:  # refused, or not answered in time: said, and on we go
            problem = f"the head did not zoom to {focal:g} mm: {exc}"
        with self._lock:
            if asked != self._asked:  # a run started or stopped it meanwhile
                return
            if problem is None:
                self.focal_mm = focal
                self.zooms += 1
            else:
                self.failed += 1
                self.failure = problem
            self.bus.publish(self.keys.zoom_status, self.status(now_s, goal))
        if problem is not None and self._said is not None:
            self._said(problem)

    def _cycle(self, now_s: float) -> tuple[float, float] | None:
        """The goal and the focal length to command now, if one is to be (else the status
        is published here)."""
        elapsed_s = CYCLE_S if self._last_cycle_s is None else now_s - self._last_cycle_s
        self._last_cycle_s = now_s
        if self._records is None:
            return None
        for record in messages(self._records.all()):
            self._newest_s = record.stamp_s
            if record.tracking:
                self._tracking_s = record.stamp_s
            self._window.add(record)
        if self._client_here:
            self._client_gone_s = None
        elif self._client_gone_s is None:
            self._client_gone_s = now_s
        if (self.policy is not None and self._client_gone_s is not None
                and now_s - self._client_gone_s > CLIENT_GONE_GRACE_S):
            self.policy = None
            gone, self._client = self._client, None
            self.bus.publish(self.keys.zoom_status, self.status(now_s))
            if self._said is not None:
                self._said(f"stopped zooming: client {gone}, which asked for it, is gone")
        if self.policy is None:
            return None
        if self._hold_until_s is None:
            self._hold_until_s = now_s + self._hold_s
        if now_s < self._hold_until_s:
            self._window.clear()
            self._newest_s = self._tracking_s = None
            self.bus.publish(self.keys.zoom_status, self.status(now_s))
            return None
        # A target the head has lost is looked for at the widest focal length, at once.
        lost = (self._newest_s is not None and self._tracking_s is not None
                and self._newest_s - self._tracking_s > LOST_AFTER_S)
        goal = self.optics.focal_min_mm if lost else self._goal(now_s)
        if lost:
            self._window.clear()  # (what comes after is a new motion to estimate)
            self._predictions.clear()
        if goal is not None:
            focal = self.policy.next_focal_mm(goal, self.focal_mm, now_s, elapsed_s)
            if focal is not None:
                return goal, round(focal, 3)
        self.bus.publish(self.keys.zoom_status, self.status(now_s, goal))
        return None

    def _goal(self, now_s: float) -> float | None:
        """The focal length the motion allows (None: too little record): the model's
        prediction for the newest period's motion, floored by the error seen in it and by
        the error's envelope extrapolated over the lead (module docstring)."""
        if self._window.span_s < MIN_WINDOW_S:
            return None
        record = self._window.view(self.model)
        exposure_t, target = record.target_t_s, record.target_deg
        t, error = record.error_t_s, record.error_deg
        if len(exposure_t) < MIN_SAMPLES or len(t) < MIN_SAMPLES:
            return None  # (the record's errors stale for most of the window: nothing to fit)
        window = estimate_motion(exposure_t, target, 0.0)
        recent_s = max(MIN_RECENT_S, 1.0 / window.freq_hz)
        newest = exposure_t >= exposure_t[-1] - recent_s
        seen = float(np.max(np.abs(error[t >= t[-1] - recent_s])))
        self.estimate = estimate_motion(exposure_t[newest], target[newest], seen,
                                        frequencies_hz=(window.freq_hz,))
        if window.explained < MIN_EXPLAINED:  # (the window's fit, not the newest period's)
            self.estimate = dataclasses.replace(self.estimate, explained=window.explained)
        predicted = predicted_error_deg(self.model, self.estimate)
        # The envelope of a sinusoid's error (a sinusoid that carries the prediction); of
        # anything else (a ramp, a turn, what the fit does not explain), |e|.
        sinusoid = (self.estimate.explained >= MIN_EXPLAINED
                    and sinusoid_error_deg(self.model, window.freq_hz,
                                           self.estimate.amplitude_deg)
                    >= ramp_error_deg(self.model, self.estimate.velocity_dps))
        envelope, slope = envelope_trend(t, error, window.freq_hz if sinusoid else None)
        assert self.policy is not None
        ahead_s = lead_s(self.model, self.optics, self.policy.margin, self.zoom_range_s)
        anticipated = envelope + max(0.0, slope) * ahead_s
        margin = self.policy.margin
        half_fov_deg = fov_deg(self.focal_mm, self.optics.sensor_width_mm) / 2
        while self._predictions and self._predictions[0][0] < now_s - GROWTH_SPAN_S:
            self._predictions.popleft()
        before_deg = min((p for _, p in self._predictions), default=math.inf)
        if (envelope > (1.0 + margin) / 2 * half_fov_deg
                or (seen > CHANGE_FLOOR * margin * self._longest_half_fov_deg
                    and seen > SEEN_GROWTH * before_deg)):
            self.policy.changed(now_s)
        prediction = max(predicted, anticipated)
        self._predictions.append((now_s, prediction))
        return goal_focal_mm(self.optics, prediction, self.policy.margin_at(now_s))
