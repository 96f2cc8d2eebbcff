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
- recorder: the recorder's own behaviour (services.recorder.recording) records every
  message as it arrives, opened and closed by queries as `fixlab run` does.
Every message is encoded and decoded as on the wire, and reaches each subscriber
`transport_s` after it was published (one hop through a router on loopback).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from protocol.backend import Exposure
from protocol.clock import ServiceClock
from protocol.codec import decode, encode
from protocol.config import ServiceConfig, load_config
from protocol.keys import Keys
from protocol.messages import (
    HeadEvent,
    HeadRecord,
    HeadStatus,
    MotionPlan,
    MotionStatus,
    SessionInfo,
    SessionTiming,
    TruthSample,
    VisionError,
    VisionStatus,
    WorldStatus,
    ZoomControlStatus,
)
from services import plans
from services.bus import Reply, Sample
from services.head.core import HeadController, HeadLoop
from services.outcome import WorldTiming, followed_problems, recording_problems
from services.params import QueryError
from services.plans import SETTLE_S, Followed, OpenSession, PlanStep, RunStep, run_plan
from services.realtime import opencv_on_one_thread
from services.recorder.recording import Recording, SessionRecorder
from services.run_result import RunError, RunResult, run_law, summarize_streams
from services.runner import answer_config
from services.sessions import Stream
from services.target_robot.core import CONTROL_RATE_HZ, MotionRefused, RobotCore, RobotLoop
from services.timing import clock_setting, session_timing
from services.virtual_bus import Scheduler, VirtualNetwork
from services.virtual_timing import VirtualTiming as VirtualTiming
from services.vision.core import TargetTracker, VisionLoop
from services.world.core import RendererChoice, WorldHealth, WorldLoop
from services.zoom_control.core import CYCLE_S, ZoomLoop
from sim.assets import TARGET_PLATE_M
from sim.render import load_texture
from sim.renderers import sim_world, virtual_sapien
from sim.scene import FixationScene

CLIENT = "virtual-engine"  # the engine's recorder/client token


# Each service stands for its own workstation: clocks that disagree, as in the paper's lab.
CLOCKS: Mapping[str, tuple[float, float]] = {  # service -> (offset_s, drift_ppm)
    "world": (0.0, 0.0), "vision": (-250.0, -20.0), "head-controller": (1000.0, 150.0),
    "target-robot": (42.0, 50.0), "recorder": (7.0, -10.0),
    "zoom-controller": (-3.0, 30.0),
}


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


class _TimedRecorder(SessionRecorder):
    """The recorder, its writing time counted (Timings.recording_s)."""

    timings: Timings

    def accept(self, session: Recording, sample: Sample) -> None:
        t0 = time.perf_counter()
        super().accept(session, sample)
        self.timings.recording_s += time.perf_counter() - t0

    def drain(self, session: Recording) -> None:  # (the samples still held, written)
        t0 = time.perf_counter()
        super().drain(session)
        self.timings.recording_s += time.perf_counter() - t0


class VirtualLab:
    """The whole lab in one process: each service's loop (its core's step, over a
    VirtualBus) scheduled at its rate on its own clock. `carry_out` interprets a run's plan
    (services.plans) as `fixlab run` does over Zenoh. `arm_limit_scale` multiplies the
    configuration's world.arm_limit_scale, for the world and the robot alike."""

    def __init__(self, config: ServiceConfig, *, timing: VirtualTiming | None = None,
                 clocks: Mapping[str, tuple[float, float]] = CLOCKS,
                 arm_limit_scale: float = 1.0, renderer: str = "projection") -> None:
        # One core: OpenCV's worker threads (render, NCC) gained ~7 % of wall time here for
        # ~25 % more CPU time, which parallel runs on the other cores need.
        opencv_on_one_thread()
        self.config = config
        self.timing = timing = timing or VirtualTiming()
        self.keys = keys = Keys(config.prefix)
        self.scheduler = sched = Scheduler()
        self.network = VirtualNetwork(sched, timing.transport_s, {
            keys.world_encoder: timing.scheduling_s, keys.world_cmd_pan: timing.scheduling_s})
        self.clocks = {name: ServiceClock(offset_s=offset, drift_ppm=drift,
                                          source=lambda: sched.now_s)
                       for name, (offset, drift) in clocks.items()}
        self.timings = Timings()
        self._build_world(arm_limit_scale, renderer)
        self._build_vision()
        self._build_head()
        self._build_robot()
        self._build_zoom_controller()
        # What the engine itself watches, as `fixlab run` does (on the time line's clock).
        self._client = self.network.endpoint(ServiceClock(source=lambda: sched.now_s))
        self._build_recorder()
        self._client.declare_liveliness(keys.recorder_client(CLIENT))
        self._sessions_ended: dict[str, SessionInfo] = {}  # as recorder/status says them
        self._recorder_status = self._client.take(keys.recorder_status, SessionInfo,
                                                  on_arrival=self._on_recorder_status)
        self._session: str | None = None  # the run's session while it records
        self._focal_seen: float | None = None
        self._target_in_view = False  # from the newest visual error
        self._ended: MotionStatus | None = None
        self._began_s = 0.0  # when the motion was asked for, on the time line
        self._timing_began: tuple[HeadStatus, VisionStatus, WorldStatus] | None = None
        self._timing: SessionTiming | None = None  # the motion's, once followed
        self._folder: Path | None = None  # where the run in progress is recorded
        self._vision_seen = self._client.take(keys.vision_error, VisionError,
                                              on_arrival=self._on_vision)
        self._status = self._client.take(keys.target_status, MotionStatus,
                                         on_arrival=self._on_status)
        self._zoom_decisions = self._client.take(keys.zoom_status, ZoomControlStatus)
        self._head_events = self._client.take(keys.head_events, HeadEvent)
        self._fields_mm: list[tuple[float, float]] = []  # the followed motion's visual errors'
        self._zooming = False  # the zoom controller zooms the run (its decisions are judged)
        self._streams: tuple[Stream, Stream] | None = None  # (truth, record) while followed
        self._record_key, self._truth_key = keys.head_record, keys.world_truth
        self.network.taps.append(self._follow)

    @classmethod
    def started(cls, config: ServiceConfig | None = None, *, seed: int = 0,
                arm_limit_scale: float = 1.0, renderer: str = "projection") -> VirtualLab:
        """A lab with this configuration (None: the lab's defaults, protocol.config
        .load_config) and world seed, run for a second so that the loop has locked on to
        the target."""
        config = config or load_config(None)
        lab = cls(msgspec.structs.replace(config, world=msgspec.structs.replace(
            config.world, seed=seed)), arm_limit_scale=arm_limit_scale, renderer=renderer)
        lab.advance(1.0)
        return lab

    # --- the services: their cores' loops, at their rates ------------------------------------

    def _build_world(self, arm_limit_scale: float, renderer: str) -> None:
        world_config = self.config.world
        world_config = msgspec.structs.replace(
            world_config, arm_limit_scale=world_config.arm_limit_scale * arm_limit_scale)
        self.world = world = sim_world(world_config, self.config.optics, renderer,
                                       virtual_sapien(self.config.vision.search_margin_deg))
        clock, sched, timings = self.clocks["world"], self.scheduler, self.timings
        self.world_loop = loop = WorldLoop(self.network.endpoint(clock), self.keys, world,
                                           clock.now_s)

        def physics() -> None:
            loop.take_commands(sched.now_s)
            t0 = time.perf_counter()
            result = world.step(render_inline=False)
            timings.physics_s += time.perf_counter() - t0
            exposure = loop.publish_step(result, clock.reading_at)
            if exposure is not None:  # rendered, and published after the world's readout
                sched.at(sched.now_s + self.timing.render_s, functools.partial(render, exposure))

        def render(exposure: Exposure) -> None:
            t0 = time.perf_counter()
            frame = world.render(exposure)
            timings.render_s += time.perf_counter() - t0
            loop.publish_field(frame, clock.reading_at)

        # Physics step n happens at n dt, so the world's time is the time line's.
        sched.every(world.dt_s, world.dt_s, physics)
        self._world_health = WorldHealth(RendererChoice(
            renderer=world.renderer.name, reason="virtual time",
            render_ms_p50=self.timing.render_s * 1e3, render_ms_p90=self.timing.render_s * 1e3,
            budget_ms=1e3 / world_config.field_rate_hz), world.dt_s, 0.0)
        self._world_steps_said = 0

    def _build_vision(self) -> None:
        v, clock, sched = self.config.vision, self.clocks["vision"], self.scheduler
        tracker = TargetTracker(
            load_texture(), TARGET_PLATE_M, self.config.optics,
            target_distance_m=v.target_distance_m, score_threshold=v.score_threshold,
            search_margin_deg=v.search_margin_deg)

        def on_field() -> None:
            # (a field the world made is never bad here: BadField is a bug, so it is raised)
            for received in loop.fields.all():
                t0 = time.perf_counter()
                found = loop.find(received)
                self.timings.ncc_s += time.perf_counter() - t0
                message = loop.message(found, self.timing.processing_s)
                ready_s = sched.now_s + self.timing.processing_s
                due_s = clock.source_at(message.stamp_s)
                sched.at(max(ready_s, due_s),
                         lambda m=message: loop.publish(m, clock.now_s()))  # type: ignore[misc]

        self.vision_loop = loop = VisionLoop(self.network.endpoint(clock), self.keys, tracker,
                                             latency_s=v.latency_s, on_arrival=on_field)

    def _build_head(self) -> None:
        clock = self.clocks["head-controller"]
        self.head_loop = loop = HeadLoop(self.network.endpoint(clock), self.keys,
                                         HeadController.from_config(self.config), clock.now_s)
        last_s: list[float] = []  # the previous cycle on the time line (its period's start)

        # The head's period is on its own (drifting) clock.
        def cycle() -> None:
            loop.cycle(clock.now_s())
            if last_s:
                loop.period.add(self.scheduler.now_s - last_s[0])
            last_s[:] = [self.scheduler.now_s]

        self.scheduler.every(clock.source_elapsed(1.0 / self.config.head.rate_hz),
                             self.timing.head_phase_s, cycle)

    def _build_robot(self) -> None:
        scene = FixationScene()  # the robot's own kinematic model, for its IK
        clock = self.clocks["target-robot"]
        # The arm the world carries (world.arm_limit_scale, here times the lab's own
        # arm_limit_scale), as the live robot plans with the one its world enforces.
        self.robot = RobotCore(lambda arc, radius, q0: scene.solve_arc(
            arc, radius, initial_q=q0), limit_scale=self.world.arm_limit_scale)
        self.robot_loop = loop = RobotLoop(self.network.endpoint(clock), self.keys,
                                           self.robot, clock.now_s)
        self.scheduler.every(clock.source_elapsed(1.0 / CONTROL_RATE_HZ),
                             self.timing.robot_phase_s, lambda: loop.cycle(clock.now_s()))

    def _build_zoom_controller(self) -> None:
        clock = self.clocks["zoom-controller"]
        self.zoom_loop = loop = ZoomLoop(self.network.endpoint(clock), self.keys,
                                         self.config.model, self.config.optics,
                                         self.world.focal_mm,
                                         zoom_range_s=self.config.world.zoom_range_s)
        self.scheduler.every(clock.source_elapsed(CYCLE_S), CYCLE_S,
                             lambda: loop.cycle(clock.now_s()))

    # --- the recorder, and what each service says of its configuration -------------------

    def _build_recorder(self) -> None:
        clock, sched = self.clocks["recorder"], self.scheduler
        self.recorder = recorder = _TimedRecorder(
            self.network.endpoint(clock), self.keys, Path("sessions"),  # (carry_out's folder)
            now_s=lambda: sched.now_s,
            log=logging.getLogger("fixlab.virtual.recorder"),
            idle_close_s=self.config.recorder.idle_close_s)
        recorder.timings = self.timings
        timing: dict[str, Any] = {"runner": "virtual", "timing": {
            **dataclasses.asdict(self.timing), "plant_delay_s": self.timing.plant_delay_s}}
        world = self.world
        for service in CLOCKS:  # each answers config/<service>, as a live service does
            service_clock = self.clocks[service]
            config = msgspec.structs.replace(self.config, clock_offset_s=service_clock.offset_s,
                                             clock_drift_ppm=service_clock.drift_ppm)
            details = dict(timing)
            if service == "head-controller":  # (the head's own, which says its law now)
                details = self.head_loop.details
                details.update(timing)
            if service == "world":
                details.update(renderer=world.renderer.name,
                               renderer_settings=world.renderer.settings(), **world.details())
            answer_config(self.network.endpoint(service_clock), self.keys, service, "virtual",
                          config, details)
        answer_config(self._client, self.keys, "analysis", "virtual", self.config,
                      {"runner": "virtual"})

    def _statuses(self) -> tuple[HeadStatus, VisionStatus, WorldStatus]:
        """Each loop's timing now, as its status would say it (virtual time: steps start on
        time, no field is dropped, every hop takes what VirtualTiming models)."""
        now_s, loop = self.scheduler.now_s, self.world_loop
        late_s = [0.0] * (loop.steps - self._world_steps_said)
        self._world_steps_said = loop.steps
        world_clock = self.clocks["world"]
        world = self._world_health.report(
            wall_s=now_s, steps=loop.steps, slips=0, fields=loop.fields, fields_dropped=0,
            late_s=late_s, render_s=[], stamp_s=world_clock.now_s(), seq=0,
            head_to_world=loop.head_to_world.snapshot(), clock=clock_setting(world_clock),
            pan_saturated_steps=loop.pan_saturated_steps, refused=loop.intake.refused)
        head_clock, vision_clock = self.clocks["head-controller"], self.clocks["vision"]
        return (self.head_loop.status(head_clock.now_s(), clock_setting(head_clock)),
                self.vision_loop.status(vision_clock.now_s(), clock_setting(vision_clock)),
                world)

    # --- what the engine watches ------------------------------------------------------------

    def _on_vision(self) -> None:
        for seen in self._vision_seen.all():
            self._focal_seen = seen.message.focal_mm
            self._target_in_view = not seen.message.lost
            if self._streams is not None:  # (a motion followed: the lens it was seen at)
                self._fields_mm.append((seen.received_s, seen.message.focal_mm))

    def _on_status(self) -> None:
        for received in self._status.all():
            if received.message.state in ("finished", "aborted"):
                self._ended = received.message

    def _follow(self, key: str, payload: bytes, _attachment: bytes | None,
                arrives_s: float) -> None:
        """The ground truth and the head's record while a motion is followed (as the live
        engine subscribes to them), with their arrival on the time line."""
        if self._streams is None:
            return
        truth, record = self._streams
        if key == self._record_key:
            r = decode(payload, HeadRecord)
            record.add_received(r.stamp_s, arrives_s, r.pan_deg, r.visual_error_deg,
                                r.tracking)
        elif key == self._truth_key:
            t = decode(payload, TruthSample)
            truth.add_received(t.stamp_s, arrives_s, t.target_deg, t.pan_deg)

    # --- the engine -------------------------------------------------------------------------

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

    def run(self, params: Mapping[str, str], *, focal_mm: float, folder: Path | None,
            name: str, frames: int = 0, settle_s: float = SETTLE_S,
            zoom_margin: float | None = None) -> RunResult:
        """One experiment (services.plans.run_plan); with `folder`, recorded there as a
        session. MotionRefused when the zoom or the motion is refused (nothing is recorded
        then)."""
        run = RunStep(name, dict(params), focal_mm, zoom_margin=zoom_margin)
        plan = run_plan(run, record=folder is not None, frames=frames, settle_s=settle_s)
        try:
            return self.carry_out(plan, folder=folder)
        except RunError as exc:
            if exc.refused:
                raise MotionRefused(str(exc), kind="busy" if exc.busy else "refused") from exc
            raise

    def carry_out(self, plan: Iterable[PlanStep], *, folder: Path | None) -> RunResult:
        """Interpret a run's plan on the time line (services.plans.carry_out), recorded in
        `folder` when it opens a session."""
        self._folder = folder
        if folder is not None:
            self.recorder.folder = folder
        try:
            return plans.carry_out(plan, self)
        finally:
            self._streams = None

    @property
    def motion_asked_s(self) -> float:
        """When the run's motion was asked for, on the time line (its MotionPlan's times
        count from there)."""
        return self._began_s

    # --- the steps of a plan (services.plans.Engine) ----------------------------------------

    def set_law(self, law: str) -> None:
        self._ask(self.keys.head_law, {"law": law}, "law")

    def set_zoom(self, focal_mm: float) -> None:
        """Zoom through head/zoom, and wait for a field at the new focal length."""
        self._ask(self.keys.head_zoom, {"focal_mm": repr(focal_mm)}, "zoom")
        if not self._run(lambda: self._focal_seen == focal_mm, self.scheduler.now_s + 3.0):
            raise RunError(f"the vision server never reported a {focal_mm:g} mm field", 1)

    def target_in_view(self, within_s: float) -> bool:
        return self._run(lambda: self._target_in_view, self.scheduler.now_s + within_s)

    def pan_and_target(self) -> tuple[float, float] | None:
        target_deg, _, pan_deg = self.world.truth()
        return pan_deg, target_deg

    def settle(self, duration_s: float) -> None:
        self.advance(duration_s)

    def auto_zoom(self, margin: float | None, focal_mm: float, hold_s: float = 0.0) -> None:
        self._zooming = False
        self._ask(self.keys.zoom_auto, {"off": "1"} if margin is None else
                  {"margin": repr(margin), "focal_mm": repr(focal_mm), "hold_s": f"{hold_s:.6f}",
                   "client": CLIENT},
                  "auto zoom")
        self._zooming = margin is not None

    def open_session(self, step: OpenSession) -> None:
        self._timing = None  # this run's, once its motion is followed
        if self._folder is not None:
            info = self._ask(self.keys.recorder_start, {
                "name": step.name, "frames": str(step.frames), "client": CLIENT,
                "experiment": json.dumps(step.experiment, separators=(",", ":"))},
                "recording")
            assert isinstance(info, SessionInfo)
            self._session = info.name

    def start_motion(self, params: dict[str, str]) -> MotionPlan:
        plan = self._ask(self.keys.target_motion, params, "motion")
        assert isinstance(plan, MotionPlan)
        self._ended = None
        self._streams = (Stream(), Stream())
        self._began_s = self.scheduler.now_s
        self._timing_began = self._statuses()
        self._zoom_decisions.all()  # (an earlier run's)
        self._head_events.all()
        self._fields_mm = []
        return plan

    def follow(self, plan: MotionPlan, focal_mm: float) -> Followed:
        began_s = self._began_s
        self._run(lambda: self._ended is not None, began_s + plan.duration_s + 10.0)
        self.advance(0.1)  # the last messages reach the recorder
        assert self._streams is not None
        truth, record = self._streams
        result = summarize_streams(plan, began_s, truth, record, self.config.model,
                                   "the lab's configuration", focal_mm,
                                   law=run_law(self.head_loop.details["law"], self.config.head))
        assert self._timing_began is not None
        (h0, v0, w0), (h1, v1, w1) = self._timing_began, self._statuses()
        self._timing = session_timing("virtual", head=(h0, h1), vision=(v0, v1),
                                      world=(w0, w1))
        result = dataclasses.replace(result, timing=self._timing)
        # (the client's clock is the time line's; the world's refusals count from the
        # motion's request, as live)
        observed = followed_problems(
            world=WorldTiming.between(w0, w1), timing=self._timing,
            zoom_decisions=[(r.received_s, r.message) for r in self._zoom_decisions.all()]
            if self._zooming else None,
            fields_mm=self._fields_mm,
            head_events=[(r.received_s, r.message) for r in self._head_events.all()],
            began_s=began_s + plan.motion_start_s, over_s=self.scheduler.now_s,
            focal_mm=focal_mm)
        if self._session is not None:
            observed += recording_problems(self._session, self._ended_early(self._session),
                                           recorder_alive=True)
        return Followed(result, self._ended, observed)

    def _on_recorder_status(self) -> None:
        for received in self._recorder_status.all():
            if received.message.state != "recording":
                self._sessions_ended[received.message.name] = received.message

    def _ended_early(self, name: str) -> SessionInfo | None:
        """The recorder's word that it ended session `name` itself (recorder/status)."""
        return self._sessions_ended.get(name)

    def close_session(self, outcome: str, reason: str) -> SessionInfo | str | None:
        name, self._session = self._session, None
        if name is None:
            return None
        early = self._ended_early(name)
        if early is not None:  # the recorder ended it first: how, it said then
            return early
        params = {"name": name, "outcome": outcome, "reason": reason}
        if self._timing is not None:
            params["timing"] = encode(self._timing).decode()
        try:
            info = self.network.query(self.keys.recorder_stop, params)
        except QueryError as exc:
            return f"the recorder could not close session {name}: {exc}"
        assert isinstance(info, SessionInfo)
        return info

    def _ask(self, key: str, params: Mapping[str, str], what: str) -> Reply:
        """A service's answer; RunError(refused) as `fixlab run` says it."""
        try:
            return self.network.query(key, params)
        except QueryError as exc:
            raise RunError(f"{what} refused: {exc}", 2, refused=True,
                           busy=exc.kind == "busy") from None
