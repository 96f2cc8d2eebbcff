"""The virtual-time runner: the lab's service cores in one process, stepped by a
discrete-event scheduler, as fast as the CPU allows and deterministic for a seed.

Each service keeps its rate, its own clock (offset and drift, so nothing can assume the
clocks agree) and its pipeline timing; what the real lab does with threads and Zenoh is
done here with events on one time line:
- world: SimWorld steps at 565 Hz; a finished exposure is rendered (for real) and its field
  published `render_s` after the exposure ends (the real world's readout);
- vision: TargetTracker matches each field (for real) and the message is published when
  the configured latency has passed since the exposure began (services.vision.core);
- head: HeadController runs at 565 Hz on its own clock and publishes its record;
- target robot: RobotCore streams setpoints at 250 Hz and logs poses at 50 Hz;
- recorder: a SessionWriter and SessionBook record every message as it arrives.
Every message is encoded and decoded as on the wire, and reaches each subscriber
`transport_s` after it was published (one hop through a router on loopback).
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import itertools
import json
import time
from collections import defaultdict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
from protocol.clock import ServiceClock, Stamper
from protocol.codec import decode, encode
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import (
    ArcSetpoint,
    EncoderSample,
    HeadEvent,
    MotionStatus,
    PanCommand,
    SessionInfo,
    TargetPose,
    VisionError,
    WorldEvent,
    ZoomCommand,
)
from services.head.core import HeadController, head_record, take_newest
from services.outcome import Problem, acquisition_problems, describe
from services.recorder.core import SessionBook
from services.recorder.store import SessionWriter, open_session
from services.reporting import Throttle
from services.runner import config_record
from services.target_robot.core import (
    CONTROL_RATE_HZ,
    POSE_LOG_RATE_HZ,
    MotionRefused,
    RobotCore,
    motion_plan,
)
from services.virtual_timing import VirtualTiming as VirtualTiming
from services.vision.core import TargetTracker, read_field, visual_error
from services.world.core import TRUTH_EVERY, CommandIntake, field_meta, truth_sample
from sim.assets import TARGET_PLATE_M
from sim.render import load_texture
from sim.scene import FixationScene
from sim.world import Exposure, SimWorld

Deliver = Callable[[bytes, bytes | None], None]


# Each service stands for its own workstation: clocks that disagree, as in the paper's lab.
CLOCKS: Mapping[str, tuple[float, float]] = {  # service -> (offset_s, drift_ppm)
    "world": (0.0, 0.0), "vision": (-250.0, -20.0), "head-controller": (1000.0, 150.0),
    "target-robot": (42.0, 50.0), "recorder": (7.0, -10.0),
}


class Scheduler:
    """A discrete-event time line: actions run in time order (ties in the order given)."""

    def __init__(self) -> None:
        self.now_s = 0.0
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._order = itertools.count()
        self.events = 0

    def at(self, time_s: float, action: Callable[[], None]) -> None:
        heapq.heappush(self._queue, (time_s, next(self._order), action))

    def every(self, period_s: float, first_s: float, action: Callable[[], None]) -> None:
        """Run `action` at first_s and every period_s after, counted from first_s (no drift
        from summing)."""
        counter = itertools.count()

        def tick() -> None:
            action()
            self.at(first_s + next(counter) * period_s, tick)

        next(counter)
        self.at(first_s, tick)

    def run_until(self, done: Callable[[], bool], limit_s: float) -> bool:
        """Run events until `done()` (checked after each) or time reaches limit_s; whether
        `done()` came true."""
        while self._queue:
            if done():
                return True
            if self._queue[0][0] > limit_s:
                self.now_s = limit_s
                return False
            self.now_s, _, action = heapq.heappop(self._queue)
            action()
            self.events += 1
        return done()


class Bus:
    """Zenoh's publish/subscribe as the lab uses it, on the scheduler: exact keys, bytes on
    the wire, each delivery `transport_s` after the publication."""

    def __init__(self, scheduler: Scheduler, transport_s: float,
                 later_s: Mapping[str, float] | None = None) -> None:
        self.scheduler = scheduler
        self.transport_s = transport_s
        self.later_s = dict(later_s or {})  # keys whose subscribers take them up later
        self._subscribers: dict[str, list[Deliver]] = defaultdict(list)
        self.taps: list[Callable[[str, bytes, bytes | None, float], None]] = []

    def subscribe(self, key: str, deliver: Deliver) -> None:
        self._subscribers[key].append(deliver)

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        arrives_s = self.scheduler.now_s + self.transport_s
        taken_s = arrives_s + self.later_s.get(key, 0.0)
        for deliver in self._subscribers.get(key, ()):
            self.scheduler.at(taken_s, functools.partial(deliver, payload, attachment))
        for tap in self.taps:  # the recorder: written as it arrives, no event needed
            tap(key, payload, attachment, arrives_s)


@dataclass
class Timings:
    """Where the runner's wall time went (the campaign benchmark's breakdown)."""

    physics_s: float = 0.0
    render_s: float = 0.0
    ncc_s: float = 0.0
    recording_s: float = 0.0
    total_s: float = 0.0
    lab_s: float = 0.0
    events: int = 0

    def add(self, other: Timings, sign: int = 1) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + sign * getattr(other, f.name))

    def scheduling_s(self) -> float:
        """Everything else: the scheduler, messages, the controller, the robot."""
        return self.total_s - self.physics_s - self.render_s - self.ncc_s - self.recording_s


@dataclass
class _Recording:
    writer: SessionWriter
    book: SessionBook
    info: SessionInfo
    started_s: float


@dataclass
class VirtualRun:
    """One finished run: its session (None when not recorded) and how it ended."""

    session: SessionInfo | None
    outcome: str
    reason: str
    timings: Timings = field(default_factory=Timings)
    lost: bool = False  # the head stopped tracking during the motion
    max_visual_error_deg: float = 0.0  # the largest the head recorded during the motion


class VirtualLab:
    """The whole lab in one process. `run` carries out one experiment like `fixlab run`
    (zoom, record, motion, follow) and returns its session."""

    def __init__(self, config: ServiceConfig | None = None, *,
                 timing: VirtualTiming | None = None,
                 clocks: Mapping[str, tuple[float, float]] = CLOCKS,
                 arm_limit_scale: float = 1.0) -> None:
        self.config = config = config or ServiceConfig()
        self.timing = timing = timing or VirtualTiming()
        self.keys = keys = Keys(config.prefix)
        self.scheduler = sched = Scheduler()
        self.bus = Bus(sched, timing.transport_s, {keys.world_encoder: timing.scheduling_s,
                                                   keys.world_cmd_pan: timing.scheduling_s})
        self.clocks = {name: ServiceClock(offset_s=offset, drift_ppm=drift,
                                          source=lambda: sched.now_s)
                       for name, (offset, drift) in clocks.items()}
        self.stampers = {name: Stamper(clock) for name, clock in self.clocks.items()}
        self.timings = Timings()
        self._recording: _Recording | None = None
        self.motion_max_error_deg = 0.0
        self.motion_lost = False
        # Whether the head tracked at any time in the experiment motion (not positioning).
        self.in_motion, self.motion_tracked = False, False
        self.bus.taps.append(self._record)
        self._build_world(arm_limit_scale)
        self._build_vision()
        self._build_head()
        self._build_robot(arm_limit_scale)

    @classmethod
    def started(cls, *, seed: int = 0, arm_limit_scale: float = 1.0) -> VirtualLab:
        """A lab with the default configuration and this world seed, run for a second so
        that the loop has locked on to the target."""
        base = ServiceConfig()
        lab = cls(msgspec.structs.replace(base, world=msgspec.structs.replace(base.world,
                                                                              seed=seed)),
                  arm_limit_scale=arm_limit_scale)
        lab.advance(1.0)
        return lab

    # --- the services ---------------------------------------------------------------------

    def _put(self, key: str, message: msgspec.Struct) -> None:
        self.bus.put(key, encode(message))

    def _stamp(self, service: str, key: str) -> tuple[float, int]:
        return self.stampers[service].next(key)

    def _build_world(self, arm_limit_scale: float) -> None:
        keys, world_config = self.keys, self.config.world
        world_config = msgspec.structs.replace(
            world_config, arm_limit_scale=world_config.arm_limit_scale * arm_limit_scale)
        self.world = world = SimWorld(world_config, self.config.optics)
        intake = CommandIntake(world)
        zooms: list[ZoomCommand] = []
        arcs: list[ArcSetpoint] = []
        pans: list[PanCommand] = []

        # Commands queue until the next step takes them, as the world service polls them.
        self.bus.subscribe(keys.world_cmd_pan, lambda p, _a: pans.append(decode(p, PanCommand)))
        self.bus.subscribe(keys.world_cmd_zoom,
                           lambda p, _a: zooms.append(decode(p, ZoomCommand)))
        self.bus.subscribe(keys.world_cmd_arc, lambda p, _a: arcs.append(decode(p, ArcSetpoint)))
        clock = self.clocks["world"]

        def physics() -> None:
            said = intake.apply(zooms=zooms, arcs=arcs, pans=pans, now_s=self.scheduler.now_s)
            for queued in (zooms, arcs, pans):
                queued.clear()
            t0 = time.perf_counter()
            result = world.step(render_inline=False)
            self.timings.physics_s += time.perf_counter() - t0
            stamp, seq = self._stamp("world", keys.world_encoder)
            self._put(keys.world_encoder,
                      EncoderSample(stamp_s=stamp, seq=seq, pan_deg=result.pan_deg))
            if world.tick % TRUTH_EVERY == 0:
                _, seq = self._stamp("world", keys.world_truth)
                self._put(keys.world_truth, truth_sample(world, stamp, seq))
            for kind, detail in said + result.events:
                stamp, seq = self._stamp("world", keys.world_events)
                self._put(keys.world_events,
                          WorldEvent(stamp_s=stamp, seq=seq, kind=kind, detail=detail))
            if result.exposure is not None:
                exposure = result.exposure
                self.scheduler.at(self.scheduler.now_s + self.timing.render_s,
                                  lambda: publish_field(exposure))

        def publish_field(exposure: Exposure) -> None:
            t0 = time.perf_counter()
            frame = world.render(exposure)
            self.timings.render_s += time.perf_counter() - t0
            _, seq = self._stamp("world", keys.world_field)
            meta = field_meta(world, frame, clock.reading_at, seq, self.timing.render_s)
            self.bus.put(keys.world_field, frame.image.tobytes(), encode(meta))

        # Physics step n happens at n dt, so the world's time is the time line's.
        self.scheduler.every(world.dt_s, world.dt_s, physics)

    def _build_vision(self) -> None:
        keys, v = self.keys, self.config.vision
        self.tracker = tracker = TargetTracker(
            load_texture(), TARGET_PLATE_M, self.config.optics,
            target_distance_m=v.target_distance_m, score_threshold=v.score_threshold,
            search_margin_deg=v.search_margin_deg)
        clock = self.clocks["vision"]
        self.vision_focal_mm: float | None = None

        def on_field(pixels: bytes, attachment: bytes | None) -> None:
            # (a field the world made is never bad here: BadField is a bug, so it is raised)
            meta, image = read_field(pixels, attachment, self.config.optics)
            arrived_s = clock.now_s()
            t0 = time.perf_counter()
            found = tracker.find(image, meta.focal_mm)
            self.timings.ncc_s += time.perf_counter() - t0
            message = visual_error(found, meta, arrived_s, self.timing.processing_s,
                                   v.latency_s)
            ready_s = self.scheduler.now_s + self.timing.processing_s
            due_s = clock.source_at(message.stamp_s)
            self.scheduler.at(max(ready_s, due_s), lambda: publish(message))

        def publish(message: VisionError) -> None:
            _, seq = self._stamp("vision", keys.vision_error)
            self.vision_focal_mm = message.focal_mm
            self._put(keys.vision_error, msgspec.structs.replace(
                message, seq=seq, stamp_s=max(clock.now_s(), message.stamp_s)))

        self.bus.subscribe(keys.world_field, on_field)

    def _build_head(self) -> None:
        keys, head = self.keys, self.config.head
        self.controller = controller = HeadController.from_config(self.config)
        ignored = Throttle()
        clock = self.clocks["head-controller"]
        # Samples queue until the next cycle takes the newest, as the head service polls them.
        encoder: list[EncoderSample] = []
        errors: list[VisionError] = []
        self.bus.subscribe(keys.world_encoder, lambda p, _a: encoder.append(
            decode(p, EncoderSample)))
        self.bus.subscribe(keys.vision_error, lambda p, _a: errors.append(
            decode(p, VisionError)))

        def cycle() -> None:
            now_s = clock.now_s()
            for kind, detail in take_newest(controller, encoder, errors, now_s, ignored):
                self.head_event(kind, detail)
            command = controller.step(now_s)
            self.motion_tracked |= self.in_motion and command.tracking
            if self.robot.running:
                self.motion_max_error_deg = max(self.motion_max_error_deg,
                                                abs(command.visual_error_deg))
                self.motion_lost |= not command.tracking
            if command.event is not None:
                self.head_event(*command.event)
            _, seq = self._stamp("head-controller", keys.world_cmd_pan)
            self._put(keys.world_cmd_pan, PanCommand(
                stamp_s=now_s, seq=seq, increment_deg=command.increment_deg))
            _, seq = self._stamp("head-controller", keys.head_record)
            self._put(keys.head_record,
                      head_record(command, controller.pan_deg, now_s, seq))

        # The head's period is on its own (drifting) clock.
        period_s = 1.0 / head.rate_hz / (1 + clock.drift_ppm * 1e-6)
        self.scheduler.every(period_s, self.timing.head_phase_s, cycle)

    def head_event(self, kind: str, detail: str) -> None:
        stamp, seq = self._stamp("head-controller", self.keys.head_events)
        self._put(self.keys.head_events,
                  HeadEvent(stamp_s=stamp, seq=seq, kind=kind, detail=detail))

    def _build_robot(self, limit_scale: float) -> None:
        keys = self.keys
        scene = FixationScene()  # the robot's own kinematic model, for its IK
        self.robot = robot = RobotCore(lambda arc, radius, q0: scene.solve_arc(
            arc, radius, initial_q=q0), limit_scale=limit_scale)
        clock = self.clocks["target-robot"]
        log_every = round(CONTROL_RATE_HZ / POSE_LOG_RATE_HZ)
        ticks = itertools.count()

        def control() -> None:
            point, said = robot.step()
            for state, kind, detail in said:
                self.say(state, kind, detail)
            if point is not None:
                stamp, seq = self._stamp("target-robot", keys.world_cmd_arc)
                self._put(keys.world_cmd_arc, ArcSetpoint(
                    stamp_s=stamp, seq=seq, arc_deg=point.arc_deg, radius_m=point.radius_m,
                    velocity_dps=point.velocity_dps))
            if next(ticks) % log_every == 0:
                stamp, seq = self._stamp("target-robot", keys.target_pose)
                self._put(keys.target_pose, TargetPose(
                    stamp_s=stamp, seq=seq, target_deg=robot.position.arc_deg,
                    radius_m=robot.position.radius_m))

        period_s = 1.0 / CONTROL_RATE_HZ / (1 + clock.drift_ppm * 1e-6)
        self.scheduler.every(period_s, self.timing.robot_phase_s, control)

    def say(self, state: str, kind: str, detail: str, plan: Any = None) -> None:
        stamp, seq = self._stamp("target-robot", self.keys.target_status)
        self._put(self.keys.target_status, MotionStatus(
            stamp_s=stamp, seq=seq, state=state, kind=kind, detail=detail, plan=plan))

    # --- the recorder ---------------------------------------------------------------------

    def _record(self, key: str, payload: bytes, attachment: bytes | None,
                arrives_s: float) -> None:
        recording = self._recording
        if recording is None or (key == self.keys.world_field and not recording.book.frames):
            return
        t0 = time.perf_counter()
        received_s = self.clocks["recorder"].reading_at(arrives_s)
        recording.writer.record(recording.book, key, payload, attachment, received_s, None)
        self.timings.recording_s += time.perf_counter() - t0

    def _start_recording(self, folder: Path, name: str, experiment: dict[str, str],
                         frames: int) -> _Recording:
        writer, info = open_session(folder, self.keys, name, experiment, frames)
        for service in CLOCKS:
            offset, drift = self.clocks[service].offset_s, self.clocks[service].drift_ppm
            config = msgspec.structs.replace(self.config, clock_offset_s=offset,
                                             clock_drift_ppm=drift)
            details: dict[str, Any] = {"runner": "virtual", "timing": {
                **dataclasses.asdict(self.timing), "plant_delay_s": self.timing.plant_delay_s}}
            if service == "world":
                details.update(renderer=self.world.renderer.name,
                               physics_rate_hz=1 / self.world.dt_s,
                               focal_mm=self.world.focal_mm)
            writer.add_config(service, config_record(service, "virtual", config, details))
        writer.add_config("analysis", config_record("analysis", "virtual", self.config,
                                                    {"runner": "virtual"}))
        recording = _Recording(writer, SessionBook(self.keys, frames=frames), info,
                               self.scheduler.now_s)
        self._recording = recording
        return recording

    def _stop_recording(self, outcome: str, reason: str) -> SessionInfo:
        recording, self._recording = self._recording, None
        assert recording is not None
        book = recording.book
        info = msgspec.structs.replace(
            recording.info, state=outcome, reason=reason,
            duration_s=self.scheduler.now_s - recording.started_s, **book.tallies())
        return recording.writer.close(info)

    # --- experiments ----------------------------------------------------------------------

    def advance(self, duration_s: float) -> None:
        """Let the lab run on its own for a while."""
        self._run(lambda: False, self.scheduler.now_s + duration_s)

    def _run(self, done: Callable[[], bool], limit_s: float) -> bool:
        t0, lab0, events0 = time.perf_counter(), self.scheduler.now_s, self.scheduler.events
        try:
            return self.scheduler.run_until(done, limit_s)
        finally:
            self.timings.total_s += time.perf_counter() - t0
            self.timings.lab_s += self.scheduler.now_s - lab0
            self.timings.events += self.scheduler.events - events0

    def set_zoom(self, focal_mm: float) -> None:
        """Zoom as `head/zoom` does, and wait for a field at the new focal length."""
        optics = self.config.optics
        if not optics.focal_min_mm <= focal_mm <= optics.focal_max_mm:
            raise MotionRefused(f"zoom refused: focal_mm={focal_mm} is outside the lens's "
                                f"[{optics.focal_min_mm:g}, {optics.focal_max_mm:g}] mm")
        stamp, seq = self._stamp("head-controller", self.keys.world_cmd_zoom)
        self._put(self.keys.world_cmd_zoom,
                  ZoomCommand(stamp_s=stamp, seq=seq, focal_mm=focal_mm))
        self.head_event("zoom", f"focal length set to {focal_mm:g} mm")
        if not self._run(lambda: self.vision_focal_mm == focal_mm, self.scheduler.now_s + 3.0):
            raise RuntimeError(f"the vision server never reported a {focal_mm:g} mm field")

    def run(self, params: Mapping[str, str], *, focal_mm: float, folder: Path | None,
            name: str, frames: int = 0, settle_s: float = 0.5) -> VirtualRun:
        """One experiment; with `folder`, recorded there as a session. MotionRefused when
        the robot refuses the motion (nothing is recorded then)."""
        before = Timings()
        before.add(self.timings)
        self.set_zoom(focal_mm)
        self.advance(settle_s)
        recording = None
        if folder is not None:
            experiment = {**dict(params), "focal_mm": repr(focal_mm)}
            recording = self._start_recording(folder, name, experiment, frames)
        outcome, reason = "failed", ""
        self.motion_max_error_deg, self.motion_lost = 0.0, False
        try:
            checked = self.robot.start(params)
            stamp, seq = self._stamp("target-robot", self.keys.target_motion)
            plan = motion_plan(checked, stamp, seq)
            self.say("started", plan.kind, f"{json.dumps(dict(params))}; "
                     f"{checked.duration_s:.2f} s", plan=plan)
            began_s = self.scheduler.now_s
            self._run(lambda: not self.robot.running, began_s + checked.motion_start_s)
            self.in_motion, self.motion_tracked = True, False
            self._run(lambda: not self.robot.running, began_s + checked.motion_end_s)
            self.in_motion = False
            problems = acquisition_problems(self.motion_tracked)
            ended = self._run(lambda: not self.robot.running,
                              began_s + checked.duration_s + 10.0)
            if not ended:
                problems.append(Problem("motion", "the target robot never said the motion "
                                                  "ended"))
            outcome, reason = ("failed", describe(problems)) if problems else ("completed", "")
            self.advance(0.1)  # the last messages reach the recorder
        except MotionRefused as exc:
            outcome, reason = "refused", str(exc)
            raise
        except KeyboardInterrupt:
            outcome, reason = "aborted", "interrupted (Ctrl-C)"
            raise
        finally:
            info = None
            if recording is not None:
                if outcome == "refused":
                    info = self._stop_recording("failed", f"motion refused: {reason}")
                    Path(info.path).unlink(missing_ok=True)
                    Path(info.path).with_suffix(".json").unlink(missing_ok=True)
                else:
                    info = self._stop_recording(outcome, reason)
        spent = Timings()
        spent.add(self.timings)
        spent.add(before, -1)
        return VirtualRun(session=info, outcome=outcome, reason=reason, timings=spent,
                          lost=self.motion_lost, max_visual_error_deg=self.motion_max_error_deg)

