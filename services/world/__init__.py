"""The world service: the simulated apparatus (sim.world.SimWorld) over Zenoh, in real time.

A physics thread steps the world at 565 Hz locked to the monotonic clock and publishes the
pan encoder every step and the ground truth every 5th (113 Hz); a render thread turns each
finished exposure into a camera field and publishes it (raw mono8 payload, CameraField JSON
attachment). A slow render never stalls physics: the render thread takes the newest
exposure, and an exposure it could not take in time is dropped and reported. Commands (pan,
zoom, arc setpoints) arrive on subscribers and are applied at the next physics step; a bad
one is refused with a logged WorldEvent and the last valid one is held.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

from protocol.backend import Exposure, SteppedBackend
from protocol.config import ServiceConfig
from services.realtime import (
    lock_memory,
    make_current_thread_realtime,
    opencv_on_one_thread,
    render_priority,
    sleep_until,
)
from services.runner import ServiceContext, run_service, service_main, service_parser
from services.timing import STATUS_PERIOD_S, clock_setting
from services.world.core import (
    RENDER_BUDGET_SHARE,
    RendererChoice,
    RendererRefused,
    WorldHealth,
    WorldLoop,
    WorldTimeStamps,
    choose_renderer,
)
from sim.render import SapienRenderer
from sim.render_cost import exposure_samples, field_costs_s, probe_sapien_cached
from sim.world import SimWorld

NAME = "world"
# The loop gives up catching up (and counts a slip) when it falls this far behind.
MAX_LAG_S = 0.05
RENDER_QUEUE_FIELDS = 1
# Fields rendered at start-up to measure a renderer's cost (SAPIEN's stops at the first
# one over budget: with the p90 of five, one over budget already decides).
PROBE_FIELDS = 5
# SAPIEN's cheapest shader: with the fixed, ambient-only lighting it draws what the default
# one does (tests/sim/test_render.py), at a fraction of the cost.
LIVE_SHADER = "minimal"


@dataclass
class WorldStats:
    """What the loop measured, logged at shutdown (and by the benchmark)."""

    steps: int = 0
    fields: int = 0
    fields_dropped: int = 0
    slips: int = 0
    started_s: float = 0.0
    stopped_s: float = 0.0
    # The last minute of physics step durations, and of how late each step started
    # against its slot on the wall clock (for the shutdown log and the benchmark).
    step_s: deque[float] = field(default_factory=lambda: deque(maxlen=565 * 60))
    late_s: deque[float] = field(default_factory=lambda: deque(maxlen=565 * 60))
    # Since the last WorldStatus (the status thread drains them): step lateness, and each
    # field's render time.
    window_late_s: deque[float] = field(default_factory=lambda: deque(maxlen=565 * 10))
    window_render_s: deque[float] = field(default_factory=lambda: deque(maxlen=60 * 10))

    def real_time_factor(self, dt_s: float) -> float:
        """Simulated time over the wall time the physics loop ran."""
        wall = self.stopped_s - self.started_s
        return self.steps * dt_s / wall if wall > 0 else 0.0


def build_world(config: ServiceConfig, log: logging.Logger) -> tuple[SimWorld, RendererChoice]:
    """The world, on the renderer its measured cost allows (services.world.core
    .choose_renderer): each renderer draws a few full exposures here first."""
    settings = config.world
    exposure_s = min(settings.exposure_s, 1.0 / settings.field_rate_hz)
    # The projection renderer first: SAPIEN's probe (a child process) would load the CPU.
    world = SimWorld(settings, config.optics)
    projection_s = field_costs_s(world.renderer, exposure_samples(world.scene, exposure_s),
                                 world.intrinsics, 4 * PROBE_FIELDS)
    sapien_cost = None
    if settings.renderer != "projection":
        sapien_cost, measured = probe_sapien_cached(
            PROBE_FIELDS, now_s=time.time(), exposure_s=exposure_s, focal_mm=settings.focal_mm,
            shader=LIVE_SHADER, give_up_above_s=RENDER_BUDGET_SHARE / settings.field_rate_hz)
        if sapien_cost.device:
            log.info("SAPIEN's renderer (%s shader): %s; first render %.1f s, fields %s ms "
                     "(%s)", sapien_cost.shader, sapien_cost.detail, sapien_cost.first_render_s,
                     ", ".join(f"{v * 1000:.1f}" for v in sapien_cost.field_s) or "none",
                     measured)
    choice = choose_renderer(settings.renderer, field_rate_hz=settings.field_rate_hz,
                             projection_s=projection_s, sapien=sapien_cost)
    if choice.renderer == "sapien":
        import sapien

        world = SimWorld(settings, config.optics, render_system=sapien.render.RenderSystem(),
                         renderer_factory=lambda scene: SapienRenderer(
                             scene, config.optics.width_px, config.optics.height_px,
                             shader=LIVE_SHADER))
    log.info("renderer: %s (%s); a field costs p50 %.2f ms, p90 %.2f ms; focal length %g mm; "
             "world at %.0f Hz, the target arm's PhysX at %.1f Hz", choice.renderer,
             choice.reason, choice.render_ms_p50, choice.render_ms_p90, world.focal_mm,
             1 / world.dt_s, 1 / world.scene.physics_dt_s)
    if choice.render_ms_p90 > choice.budget_ms:
        log.warning("the %s renderer itself takes p90 %.1f ms per field here, over the %.1f ms "
                    "budget: expect dropped fields (world/status counts them)", choice.renderer,
                    choice.render_ms_p90, choice.budget_ms)
    return world, choice


class WorldRunner:
    """The threads and Zenoh I/O around one world (a SteppedBackend)."""

    def __init__(self, context: ServiceContext, world: SteppedBackend,
                 choice: RendererChoice) -> None:
        self.context = context
        self.world = world
        self.choice = choice
        self.stats = WorldStats()
        # The newest exposure wins: a render thread starved of the CPU drops a field rather
        # than fall behind (a backlog would add its length to the loop's delay for good).
        self._exposures: queue.Queue[Exposure] = queue.Queue(maxsize=RENDER_QUEUE_FIELDS)
        # Commands are taken by the physics thread itself, between steps (polled inboxes): no
        # callback thread competes with it for the interpreter (with them, 1 % of steps
        # started 16-27 ms late in the full lab; without, 3.6-5 ms).
        self.loop = WorldLoop(context, context.keys, world, context.clock.now_s,
                              said=self._log)
        self._stamps = WorldTimeStamps(0.0, context.clock.elapsed)
        self._threads = [threading.Thread(target=self._physics, name="physics", daemon=True),
                         threading.Thread(target=self._render, name="render", daemon=True),
                         threading.Thread(target=self._report, name="status", daemon=True)]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def join(self, timeout_s: float = 5.0) -> None:
        for thread in self._threads:
            thread.join(timeout_s)

    def stamp(self, world_time_s: float) -> float:
        """The world clock's reading at a moment of world (simulation) time."""
        return self._stamps.stamp(world_time_s)

    def _log(self, kind: str, detail: str) -> None:
        log = self.context.log.warning if kind in ("refused", "field_dropped") else (
            self.context.log.info)
        log("%s: %s", kind, detail)

    def _physics(self) -> None:
        world, stop, loop = self.world, self.context.stop, self.loop
        make_current_thread_realtime(self.context.config.realtime_priority, "physics loop",
                                     self.context.log)
        dt = world.dt_s
        start = time.monotonic()
        self.stats.started_s = start
        self._stamps = WorldTimeStamps(self.context.clock.now_s() - world.time_s,
                                       self.context.clock.elapsed)
        next_s = start
        try:
            while not stop.is_set():
                late_s = time.monotonic() - next_s
                self.stats.late_s.append(late_s)
                self.stats.window_late_s.append(late_s)
                loop.take_commands(time.monotonic())
                t0 = time.perf_counter()
                result = world.step(render_inline=False)
                self.stats.step_s.append(time.perf_counter() - t0)
                self.stats.steps += 1
                exposure = loop.publish_step(result, self.stamp)
                if exposure is not None:
                    self._hand_over(exposure)
                next_s += dt
                lag = time.monotonic() - next_s
                if lag > MAX_LAG_S:  # fell too far behind: resume from now, world time slips
                    self.stats.slips += 1
                    next_s = time.monotonic()
                    self._stamps.resumed(world.time_s, self.context.clock.now_s() - world.time_s)
                elif lag < 0:
                    sleep_until(next_s)
        except Exception:
            self.context.log.exception("physics loop failed; stopping the world")
            stop.set()
        finally:
            self.stats.stopped_s = time.monotonic()

    def _hand_over(self, exposure: Exposure) -> None:
        try:
            self._exposures.put_nowait(exposure)
        except queue.Full:
            try:
                dropped = self._exposures.get_nowait()
            except queue.Empty:
                dropped = None
            self._exposures.put_nowait(exposure)
            if dropped is not None:
                self.stats.fields_dropped += 1
                self.loop.event("field_dropped", f"field {dropped.index} not rendered in time")

    def _render(self) -> None:
        stop = self.context.stop
        make_current_thread_realtime(render_priority(self.context.config.realtime_priority),
                                     "render thread", self.context.log)
        try:
            while not stop.is_set():
                try:
                    exposure = self._exposures.get(timeout=0.1)
                except queue.Empty:
                    continue
                t0 = time.perf_counter()
                frame = self.world.render(exposure)
                self.stats.window_render_s.append(time.perf_counter() - t0)
                # Read out only once the exposure has ended on the world's clock: a step's
                # end is computed up to a step ahead of it, and a field can render faster
                # (vision refuses a field whose readout came before its exposure's end).
                early_s = self.stamp(frame.exposure_end_s) - self.context.clock.now_s()
                if early_s > 0:
                    sleep_until(time.monotonic() + early_s)
                self.loop.publish_field(frame, self.stamp)
                self.stats.fields += 1
        except Exception:
            self.context.log.exception("render loop failed; stopping the world")
            stop.set()


    def _report(self) -> None:
        """Publish WorldStatus once a period (its numbers from services.world.core
        .WorldHealth), on a thread of its own, off the physics loop's path."""
        stats, stop, keys = self.stats, self.context.stop, self.context.keys
        while not stats.started_s:  # the physics thread stamps its start
            if stop.wait(0.01):
                return
        health = WorldHealth(self.choice, self.world.dt_s, stats.started_s)
        next_s = stats.started_s + STATUS_PERIOD_S
        behind = False
        try:
            while not stop.wait(max(0.0, next_s - time.monotonic())):
                next_s += STATUS_PERIOD_S
                stamp_s, seq = self.context.stamper.next(keys.world_status)
                status = health.report(
                    wall_s=time.monotonic(), steps=stats.steps, slips=stats.slips,
                    fields=stats.fields, fields_dropped=stats.fields_dropped,
                    late_s=_drain(stats.window_late_s), render_s=_drain(stats.window_render_s),
                    stamp_s=stamp_s, seq=seq, head_to_world=self.loop.head_to_world.snapshot(),
                    clock=clock_setting(self.context.clock),
                    pan_saturated_steps=self.loop.pan_saturated_steps,
                    refused=self.loop.intake.refused)
                self.context.publish(keys.world_status, status)
                # Said when it starts and when it ends, not every second.
                now_behind = status.window_real_time_factor < 0.95
                if now_behind != behind:
                    behind = now_behind
                    (self.context.log.warning if behind else self.context.log.info)(
                        "world %s real time: real-time factor %.3f over the last %.1f s "
                        "(%.3f since start), %d slips, %d fields dropped",
                        "behind" if behind else "back at", status.window_real_time_factor,
                        status.window_s, status.real_time_factor, status.slips,
                        status.fields_dropped)
        except Exception:
            self.context.log.exception("status loop failed; the world goes on without it")


def _drain(values: deque[float]) -> list[float]:
    """Take what another thread appended (deque's append and popleft are thread-safe)."""
    taken = []
    for _ in range(len(values)):
        taken.append(values.popleft())
    return taken


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Serve the simulated world until SIGTERM/SIGINT."""
    try:
        world, choice = build_world(config, log)
    except (RendererRefused, RuntimeError, ValueError) as exc:
        log.error("cannot build the world: %s", exc)
        return 2
    if config.lock_memory:
        lock_memory("world", log)
    opencv_on_one_thread()
    runners: list[WorldRunner] = []

    def setup(context: ServiceContext) -> None:
        context.details.update(choice.details(), **world.details())
        runner = WorldRunner(context, world, choice)
        runners.append(runner)
        context.keep_transport_realtime()
        context.at_stop(runner.join)
        runner.start()

    code = run_service(NAME, config, setup, log=log)
    for runner in runners:
        s = runner.stats
        late_ms = sorted(x * 1e3 for x in s.late_s) or [math.nan]
        log.info("world ran %d steps (real-time factor %.3f), %d fields (%d dropped), %d slips; "
                 "steps started late by median %.3f ms, p99 %.3f ms", s.steps,
                 s.real_time_factor(world.dt_s), s.fields, s.fields_dropped, s.slips,
                 late_ms[len(late_ms) // 2], late_ms[int(len(late_ms) * 0.99)])
    return code


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)

