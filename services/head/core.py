"""The head controller's pure core: the paper's proportional law (section 4.1).

Each cycle (565 Hz) it takes the latest encoder reading and the latest visual error and
commands a position increment of K_C x visual error (the pan motor turns it into a
velocity, see protocol.messages.PanCommand). K_V is not a controller gain: it is what the
optics do to the error before the controller sees it. With no fresh visual error for
`hold_after_s`, or the target reported lost, it commands nothing (0) and says so; held
for `home_after_s` with the target lost, it turns the pan back home (0 deg, where the
target robot parks) until vision finds the target again.

It ignores, and says so, readings that cannot be real (forged, or corrupted on the way):
an encoder reading that is not a number, beyond the pan axis's stops, or farther from the
last one than the motor's top speed goes in the time between; a visual error that is not
a number, or beyond half the field of view at its field's focal length (the camera cannot
see a target there), or from a focal length outside the lens.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from protocol.config import HEAD_LAWS, ServiceConfig
from protocol.keys import Keys
from protocol.messages import (
    ClockSetting,
    EncoderSample,
    HeadEvent,
    HeadRecord,
    HeadStatus,
    Optics,
    PanCommand,
    VisionError,
    ZoomCommand,
)
from services.bus import Bus, Sequences, messages
from services.head.laws import ControlLaw, ProportionalLaw, law_from_config
from services.params import QueryError, choice, number, only
from services.reporting import Throttle, shorten
from services.timing import DurationCounter
from sim.camera import intrinsics

# An encoder reading may be this much farther than the motor's top speed covers since the
# last one (the readings' arrival jitters against the head's cycle).
ENCODER_SLACK_S = 0.02


@dataclass(frozen=True, slots=True, kw_only=True)
class Plausible:
    """What real readings can be: the pan axis's stops and top speed, and the lens."""

    pan_limit_deg: float = 90.0
    max_pan_speed_dps: float = 300.0
    optics: Optics = field(default_factory=Optics)

    @classmethod
    def from_config(cls, config: ServiceConfig) -> Plausible:
        return cls(pan_limit_deg=config.world.pan_limit_deg,
                   max_pan_speed_dps=config.world.max_pan_speed_dps, optics=config.optics)

    def half_fov_deg(self, focal_mm: float) -> float:
        k = intrinsics(self.optics, focal_mm)
        return math.degrees(math.atan((k.width_px / 2) / k.fx_px))


@dataclass(frozen=True, slots=True)
class Command:
    increment_deg: float
    tracking: bool
    visual_error_deg: float
    visual_error_age_s: float
    # ("holding" | "tracking" | "homing", why), when the state changes
    event: tuple[str, str] | None


# Homing: each cycle a share of the pan angle, at most a cap: with the motor's K_A of about
# 55/s the pan comes home with a time constant of about 0.45 s, at most about 11 deg/s.
HOME_SHARE_PER_CYCLE = 0.04
HOME_MAX_INCREMENT_DEG = 0.2


class HeadController:
    def __init__(self, *, K_C: float, hold_after_s: float, home_after_s: float = 0.0,
                 plausible: Plausible | None = None, law: ControlLaw | None = None) -> None:
        self.K_C = K_C
        self.law: ControlLaw = law or ProportionalLaw(K_C)
        self.laws: dict[str, ControlLaw] = {self.law.name: self.law}  # what head/law may choose
        self.hold_after_s = hold_after_s
        self.home_after_s = home_after_s
        self._lost_since_s: float | None = None  # holding with the target lost, since
        self._homing = False
        self.plausible = plausible or Plausible()
        self.pan_deg = 0.0
        self._encoder_s: float | None = None  # when the last reading was taken
        self._error: VisionError | None = None
        self._error_received_s = float("-inf")
        self._tracking = False

    @classmethod
    def from_config(cls, config: ServiceConfig) -> HeadController:
        laws = {name: law_from_config(config, name) for name in HEAD_LAWS}
        controller = cls(K_C=config.head.K_C, hold_after_s=config.head.hold_after_s,
                         home_after_s=config.head.home_after_s,
                         plausible=Plausible.from_config(config), law=laws[config.head.law])
        controller.laws = laws
        return controller

    def on_encoder(self, pan_deg: float, now_s: float | None = None) -> None:
        self.pan_deg = pan_deg
        if now_s is not None:
            self._encoder_s = now_s

    def encoder_problem(self, pan_deg: float, now_s: float) -> str | None:
        """Why an encoder reading at `now_s` cannot be real, or None."""
        p = self.plausible
        if not (math.isfinite(pan_deg) and abs(pan_deg) <= p.pan_limit_deg):
            return (f"encoder reading {shorten(pan_deg)} deg ignored: beyond the pan axis's "
                    f"+-{p.pan_limit_deg:g} deg stops")
        if self._encoder_s is not None:
            reach_deg = p.max_pan_speed_dps * (now_s - self._encoder_s + ENCODER_SLACK_S)
            if abs(pan_deg - self.pan_deg) > reach_deg:
                jump_deg = pan_deg - self.pan_deg
                return (f"encoder reading {pan_deg:.6g} deg ignored: {jump_deg:+.4g} deg from "
                        f"the last, more than the motor's top speed {p.max_pan_speed_dps:g} "
                        f"deg/s covers since ({reach_deg:.3g} deg)")
        return None

    def error_problem(self, error: VisionError) -> str | None:
        """Why a visual error cannot have come from the camera, or None."""
        lens = self.plausible.optics.lens_problem(error.focal_mm)
        if lens is not None:
            return f"visual error ignored: {lens}"
        if not (math.isfinite(error.visual_error_deg) and math.isfinite(error.score)):
            return (f"visual error {shorten(error.visual_error_deg)} deg (score "
                    f"{shorten(error.score)}) ignored: not a number")
        half_fov_deg = self.plausible.half_fov_deg(error.focal_mm)
        if abs(error.visual_error_deg) > half_fov_deg * (1 + 1e-9):
            return (f"visual error {error.visual_error_deg:.6g} deg ignored: beyond half the "
                    f"field of view ({half_fov_deg:.3g} deg at {error.focal_mm:g} mm)")
        return None

    def on_visual_error(self, error: VisionError, received_s: float) -> None:
        self._error = error
        self._error_received_s = received_s

    def step(self, now_s: float) -> Command:
        """The command for this cycle, at `now_s` on the head's clock."""
        error = self._error
        age_s = now_s - self._error_received_s
        if error is None:
            tracking, why = False, "no visual error yet"
        elif error.lost:
            tracking, why = False, f"the vision server lost the target (score {error.score:.2f})"
        elif age_s > self.hold_after_s:
            tracking, why = False, (f"no visual error for {age_s * 1e3:.0f} ms "
                                    f"(> {self.hold_after_s * 1e3:.0f} ms)")
        else:
            tracking, why = True, "visual errors arriving"
        event = None
        if tracking != self._tracking:
            event = ("tracking" if tracking else "holding", why)
            self._tracking = tracking
        value = error.visual_error_deg if error is not None and not error.lost else 0.0
        if not tracking:
            self.law.reset()
        increment_deg = (self.law.command(now_s, self.pan_deg, value, self._error_received_s,
                                          error.stamp_s if error is not None else None)
                         if tracking else 0.0)
        homing_event = self._home(now_s, lost=error is not None and error.lost)
        if homing_event is not None:
            event = event or homing_event
        if self._homing:
            increment_deg = -max(-HOME_MAX_INCREMENT_DEG, min(
                HOME_MAX_INCREMENT_DEG, HOME_SHARE_PER_CYCLE * self.pan_deg))
        return Command(increment_deg=increment_deg, tracking=tracking,
                       visual_error_deg=value, visual_error_age_s=age_s if error else 0.0,
                       event=event)

    def _home(self, now_s: float, *, lost: bool) -> tuple[str, str] | None:
        """Start homing once the target has been lost for home_after_s (while holding),
        stop when tracking resumes; the event when that changes."""
        if self._tracking or not lost:
            self._lost_since_s = None
            if self._homing:
                self._homing = False
                if not self._tracking:  # (tracking says so itself)
                    return ("holding", "homing ended: the target is no longer reported lost")
            return None
        if self._lost_since_s is None:
            self._lost_since_s = now_s
        if (not self._homing and self.home_after_s > 0
                and now_s - self._lost_since_s >= self.home_after_s):
            self._homing = True
            return ("homing", f"the target lost for {now_s - self._lost_since_s:.1f} s: turning "
                              f"the pan from {self.pan_deg:.1f} deg back home (0 deg), where "
                              "the target robot parks")
        return None


def head_record(command: Command, pan_deg: float, stamp_s: float, seq: int) -> HeadRecord:
    """The paper's data record of one cycle."""
    return HeadRecord(stamp_s=stamp_s, seq=seq, pan_deg=pan_deg,
                      visual_error_deg=command.visual_error_deg,
                      visual_error_age_s=command.visual_error_age_s,
                      increment_deg=command.increment_deg, tracking=command.tracking)


def take_newest(controller: HeadController, encoder: list[EncoderSample],
                errors: list[VisionError], now_s: float, throttle: Throttle
                ) -> list[tuple[str, str]]:
    """Hand the controller the newest plausible encoder reading and visual error that
    arrived since the last cycle (the error counts as received now), and empty both lists.
    Every implausible one among them is said, older or newer than the one taken.
    Returns the ("ignored", why) events to say, a few a second of each kind and then a
    count (`throttle`, on the head's clock)."""
    said: list[tuple[str, str]] = []

    def ignored(kind: str, why: str) -> None:
        if throttle.admit(kind, now_s):
            said.append(("ignored", why))

    # Every reading is judged, not only those newer than the one taken: a forged reading
    # followed by a real one within a cycle is still said.
    newest_pan_deg: float | None = None
    for sample in reversed(encoder):
        problem = controller.encoder_problem(sample.pan_deg, now_s)
        if problem is not None:
            ignored("encoder", problem)
        elif newest_pan_deg is None:
            newest_pan_deg = sample.pan_deg
    if newest_pan_deg is not None:
        controller.on_encoder(newest_pan_deg, now_s)
    newest_error: VisionError | None = None
    for message in reversed(errors):
        problem = controller.error_problem(message)
        if problem is not None:
            ignored("visual error", problem)
        elif newest_error is None:
            newest_error = message
    if newest_error is not None:
        controller.on_visual_error(newest_error, now_s)
    for kind, held, span_s in throttle.summaries(now_s):
        said.append(("ignored", f"{held} more {kind} readings ignored in the last "
                                f"{span_s:.1f} s (not each said)"))
    encoder.clear()
    errors.clear()
    return said


class HeadLoop:
    """The head controller's service over a Bus, the same in both runners: `cycle(now_s)`
    takes the newest encoder reading and visual error, steps the controller, and publishes
    the pan command and the paper's record; it answers head/zoom (`zoom`). `said` hears
    every event as it is published (the live service logs it)."""

    def __init__(self, bus: Bus, keys: Keys, controller: HeadController,
                 now_s: Callable[[], float], *,
                 said: Callable[[str, str], None] | None = None,
                 details: dict[str, Any] | None = None) -> None:
        self.bus, self.keys, self.controller = bus, keys, controller
        # What config/head-controller says beside the configuration (read at each query):
        # the law the head runs now, which a run's head/law may have changed since start-up.
        self.details = details if details is not None else {}
        self.details["law"] = controller.law.name
        self.now_s = now_s  # the head's clock, for when a query comes
        self._said = said
        self._seq = Sequences()
        self._ignored = Throttle()  # what the head ignores, said a few times a second
        # Polled each cycle: no callback thread competes with the loop for the interpreter.
        self._pan_key, self._record_key = keys.world_cmd_pan, keys.head_record  # every cycle
        self._encoder = bus.take(keys.world_encoder, EncoderSample)
        self._errors = bus.take(keys.vision_error, VisionError)
        bus.answer(keys.head_zoom, self._zoom_query)
        bus.answer(keys.head_law, self._law_query)
        self.cycles = 0
        # Timing (services/timing.py), said by `publish_status`: each visual error's age when
        # a cycle takes it; the runner counts the loop's periods and missed cycles.
        self.vision_to_head = DurationCounter()
        self.period = DurationCounter()
        self.missed = 0

    def cycle(self, now_s: float) -> Command:
        """One control cycle at `now_s` on the head's clock."""
        pan_key, record_key = self._pan_key, self._record_key
        errors = self._errors.all()
        for error in errors:
            self.vision_to_head.add(now_s - error.message.stamp_s)
        for kind, detail in take_newest(self.controller, messages(self._encoder.all()),
                                        messages(errors), now_s, self._ignored):
            self.event(kind, detail, now_s)
        command = self.controller.step(now_s)
        if command.event is not None:
            self.event(*command.event, now_s)
        self.bus.publish(pan_key, PanCommand(
            stamp_s=now_s, seq=self._seq.next(pan_key), increment_deg=command.increment_deg))
        self.bus.publish(record_key, head_record(
            command, self.controller.pan_deg, now_s, self._seq.next(record_key)))
        self.cycles += 1
        return command

    def status(self, now_s: float, clock: ClockSetting) -> HeadStatus:
        """The head's timing since it started (the next HeadStatus of head/status)."""
        return HeadStatus(
            stamp_s=now_s, seq=self._seq.next(self.keys.head_status),
            period=self.period.snapshot(), missed=self.missed, cycles=self.cycles,
            vision_to_head=self.vision_to_head.snapshot(), clock=clock)

    def publish_status(self, now_s: float, clock: ClockSetting) -> None:
        self.bus.publish(self.keys.head_status, self.status(now_s, clock))

    def event(self, kind: str, detail: str, now_s: float) -> None:
        if self._said is not None:
            self._said(kind, detail)
        self.bus.publish(self.keys.head_events, HeadEvent(
            stamp_s=now_s, seq=self._seq.next(self.keys.head_events), kind=kind,
            detail=detail))

    def zoom(self, focal_mm: float, now_s: float) -> None:
        """Forward a zoom to the world (QueryError for one the lens cannot do)."""
        optics = self.controller.plausible.optics
        lens = optics.lens_problem(focal_mm)
        if lens is not None:
            raise QueryError(f"zoom refused: {lens}; allowed {optics.lens_range}",
                             parameter="focal_mm",
                             allowed=f"{optics.lens_range} (the lens's range)")
        self.bus.publish(self.keys.world_cmd_zoom, ZoomCommand(
            stamp_s=now_s, seq=self._seq.next(self.keys.world_cmd_zoom), focal_mm=focal_mm))
        self.event("zoom", f"focal length set to {focal_mm:g} mm", now_s)

    def _law_query(self, params: Mapping[str, str]) -> str:
        only(params, ("law",))
        name = choice(params, "law", self.controller.laws)
        if name != self.controller.law.name:
            self.controller.law = self.controller.laws[name]
            self.controller.law.reset()
            self.details["law"] = name
            self.event("law", f"control law set to {name}", self.now_s())
        return json.dumps({"law": name})

    def _zoom_query(self, params: Mapping[str, str]) -> str:
        only(params, ("focal_mm",))
        focal_mm = number(params, "focal_mm", within=(-math.inf, math.inf),
                          allowed=f"{self.controller.plausible.optics.lens_range} (the lens's "
                          "range)")
        self.zoom(focal_mm, self.now_s())
        return json.dumps({"focal_mm": focal_mm})
