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

from protocol.codec import encode
from protocol.config import ServiceConfig
from protocol.messages import (
    ArcSetpoint,
    EncoderSample,
    PanCommand,
    WorldEvent,
    ZoomCommand,
)
from services.runner import ServiceContext, run_service, service_main, service_parser
from services.world.core import TRUTH_EVERY, apply_commands, field_meta, truth_sample
from sim.render import SapienRenderer, vulkan_device_available
from sim.world import Exposure, SimWorld

NAME = "world"
# The loop gives up catching up (and counts a slip) when it falls this far behind.
MAX_LAG_S = 0.05
RENDER_QUEUE_FIELDS = 1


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

    def real_time_factor(self, dt_s: float) -> float:
        """Simulated time over the wall time the physics loop ran."""
        wall = self.stopped_s - self.started_s
        return self.steps * dt_s / wall if wall > 0 else 0.0


def choose_renderer(name: str) -> str:
    if name == "auto":
        return "sapien" if vulkan_device_available() else "projection"
    if name == "sapien" and not vulkan_device_available():
        raise RuntimeError("renderer 'sapien' asked for, but SAPIEN finds no Vulkan device here")
    return name


def build_world(config: ServiceConfig, log: logging.Logger) -> SimWorld:
    renderer = choose_renderer(config.world.renderer)
    if renderer == "sapien":
        import sapien

        world = SimWorld(config.world, config.optics, render_system=sapien.render.RenderSystem(),
                         renderer_factory=lambda scene: SapienRenderer(
                             scene.scene, scene.layout.plate_size_m, config.optics.width_px,
                             config.optics.height_px))
    else:
        world = SimWorld(config.world, config.optics)
    why = "" if config.world.renderer != "auto" else (
        " (a Vulkan device was found)" if renderer == "sapien"
        else " (no Vulkan device for SAPIEN's renderer here)")
    log.info("renderer: %s%s; focal length %g mm; physics at %.0f Hz", world.renderer.name, why,
             world.focal_mm, 1 / world.dt_s)
    return world


class WorldRunner:
    """The threads and Zenoh I/O around one SimWorld."""

    def __init__(self, context: ServiceContext, world: SimWorld) -> None:
        self.context = context
        self.world = world
        self.stats = WorldStats()
        # The newest exposure wins: a render thread starved of the CPU drops a field rather
        # than fall behind (a backlog would add its length to the loop's delay for good).
        self._exposures: queue.Queue[Exposure] = queue.Queue(maxsize=RENDER_QUEUE_FIELDS)
        keys = context.keys
        self._encoder = context.declare_publisher(keys.world_encoder)
        self._truth = context.declare_publisher(keys.world_truth)
        self._fields = context.declare_publisher(keys.world_field)
        self._events = context.declare_publisher(keys.world_events)
        # Commands are taken by the physics thread itself, between steps: no callback thread
        # competes with it for the interpreter (with them, 1 % of steps started 16-27 ms late
        # in the full lab; without, 3.6-5 ms).
        self._pan_commands = context.declare_polled_subscriber(keys.world_cmd_pan, PanCommand)
        self._zoom_commands = context.declare_polled_subscriber(keys.world_cmd_zoom, ZoomCommand)
        self._arc_commands = context.declare_polled_subscriber(keys.world_cmd_arc, ArcSetpoint)
        self._epoch_s = 0.0
        self._threads = [threading.Thread(target=self._physics, name="physics", daemon=True),
                         threading.Thread(target=self._render, name="render", daemon=True)]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def join(self, timeout_s: float = 5.0) -> None:
        for thread in self._threads:
            thread.join(timeout_s)

    def stamp(self, world_time_s: float) -> float:
        """The world clock's reading at a moment of world (simulation) time."""
        clock = self.context.clock
        return self._epoch_s + world_time_s * (1.0 + clock.drift_ppm * 1e-6)

    def event(self, kind: str, detail: str) -> None:
        log = self.context.log.warning if kind in ("refused", "field_dropped") else (
            self.context.log.info)
        log("%s: %s", kind, detail)
        stamp_s, seq = self.context.stamper.next(self.context.keys.world_events)
        self._events.put(encode(WorldEvent(stamp_s=stamp_s, seq=seq, kind=kind, detail=detail)))

    def _physics(self) -> None:
        world, stop, keys = self.world, self.context.stop, self.context.keys
        stamper = self.context.stamper
        dt = world.dt_s
        start = time.monotonic()
        self.stats.started_s = start
        self._epoch_s = self.context.clock.now_s() - world.time_s
        next_s = start
        try:
            while not stop.is_set():
                self.stats.late_s.append(time.monotonic() - next_s)
                apply_commands(world, zooms=self._zoom_commands(), arcs=self._arc_commands(),
                               pans=self._pan_commands(),
                               refused=lambda detail: self.event("refused", detail))
                t0 = time.perf_counter()
                result = world.step(render_inline=False)
                self.stats.step_s.append(time.perf_counter() - t0)
                self.stats.steps += 1
                stamp = self.stamp(result.time_s)
                _, seq = stamper.next(keys.world_encoder)
                self._encoder.put(encode(EncoderSample(stamp_s=stamp, seq=seq,
                                                       pan_deg=result.pan_deg)))
                if world.tick % TRUTH_EVERY == 0:
                    _, seq = stamper.next(keys.world_truth)
                    self._truth.put(encode(truth_sample(world, stamp, seq)))
                for kind, detail in result.events:
                    self.event(kind, detail)
                if result.exposure is not None:
                    self._hand_over(result.exposure)
                next_s += dt
                lag = time.monotonic() - next_s
                if lag > MAX_LAG_S:  # fell too far behind: resume from now, world time slips
                    self.stats.slips += 1
                    next_s = time.monotonic()
                    self._epoch_s = self.context.clock.now_s() - world.time_s
                elif lag < 0:
                    time.sleep(-lag)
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
                self.event("field_dropped", f"field {dropped.index} not rendered in time")

    def _render(self) -> None:
        keys, stop = self.context.keys, self.context.stop
        try:
            while not stop.is_set():
                try:
                    exposure = self._exposures.get(timeout=0.1)
                except queue.Empty:
                    continue
                frame = self.world.render(exposure)
                _, seq = self.context.stamper.next(keys.world_field)
                readout_s = self.context.clock.now_s() - self.stamp(frame.exposure_end_s)
                meta = field_meta(self.world, frame, self.stamp, seq, readout_s)
                self._fields.put(frame.image.tobytes(), attachment=encode(meta))
                self.stats.fields += 1
        except Exception:
            self.context.log.exception("render loop failed; stopping the world")
            stop.set()


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Serve the simulated world until SIGTERM/SIGINT."""
    try:
        world = build_world(config, log)
    except (RuntimeError, ValueError) as exc:
        log.error("cannot build the world: %s", exc)
        return 2
    runners: list[WorldRunner] = []

    def setup(context: ServiceContext) -> None:
        context.details.update(renderer=world.renderer.name, physics_rate_hz=1 / world.dt_s,
                               focal_mm=world.focal_mm)
        runner = WorldRunner(context, world)
        runners.append(runner)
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

