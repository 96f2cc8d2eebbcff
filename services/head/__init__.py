"""The head-controller service: closes the fixation loop at 565 Hz on its own clock.

It subscribes to the pan encoder (`world/encoder`) and the visual error (`vision/error`),
sends the pan command (`world/cmd/pan`) every cycle, and publishes the paper's data record
(`head/record`: pan angle, latest visual error and its age, command) at the same rate,
stamped on the head's clock; this record is what the analysis reconstructs the target from.
`head/zoom?focal_mm=F` forwards a zoom to the world, refusing one outside the lens.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Sequence

import zenoh

from protocol.codec import encode
from protocol.config import ServiceConfig
from protocol.messages import (
    EncoderSample,
    HeadEvent,
    PanCommand,
    VisionError,
    ZoomCommand,
)
from services.head.core import HeadController, head_record, take_newest
from services.params import number, only
from services.realtime import make_current_thread_realtime
from services.reporting import Throttle
from services.runner import ServiceContext, query_params, run_service, service_main, service_parser

NAME = "head-controller"


class HeadService:
    def __init__(self, context: ServiceContext) -> None:
        self.context = context
        head = context.config.head
        self.controller = HeadController.from_config(context.config)
        self._ignored = Throttle()  # what the head ignores, said a few times a second
        self.period_s = 1.0 / head.rate_hz
        # Loop timing, for the shutdown log and the benchmark: the last minute of periods.
        self.periods_s: deque[float] = deque(maxlen=round(head.rate_hz * 60))
        self.missed = 0
        keys = context.keys
        self._command = context.declare_publisher(keys.world_cmd_pan)
        self._record = context.declare_publisher(keys.head_record)
        self._events = context.declare_publisher(keys.head_events)
        self._zoom = context.declare_publisher(keys.world_cmd_zoom)
        # The control loop takes the encoder and the visual errors itself, each cycle: no
        # callback thread competes with it for the interpreter (they delayed its cycles).
        self._encoder = context.declare_polled_subscriber(keys.world_encoder, EncoderSample)
        self._errors = context.declare_polled_subscriber(keys.vision_error, VisionError)
        context.declare_queryable(keys.head_zoom, self._on_zoom)
        self._thread = threading.Thread(target=self._loop, name="control", daemon=True)

    def _on_zoom(self, query: zenoh.Query) -> None:
        optics = self.context.config.optics
        params = query_params(query)
        only(params, ("focal_mm",))
        focal_mm = number(params, "focal_mm", within=(optics.focal_min_mm, optics.focal_max_mm),
                          low_inclusive=True, allowed=f"[{optics.focal_min_mm:g}, "
                          f"{optics.focal_max_mm:g}] mm (the lens's range)")
        stamp_s, seq = self.context.stamper.next(self.context.keys.world_cmd_zoom)
        self._zoom.put(encode(ZoomCommand(stamp_s=stamp_s, seq=seq, focal_mm=focal_mm)))
        self.event("zoom", f"focal length set to {focal_mm:g} mm")
        query.reply(self.context.keys.head_zoom, json.dumps({"focal_mm": focal_mm}))

    def event(self, kind: str, detail: str) -> None:
        self.context.log.info("%s: %s", kind, detail)
        stamp_s, seq = self.context.stamper.next(self.context.keys.head_events)
        self._events.put(encode(HeadEvent(stamp_s=stamp_s, seq=seq, kind=kind, detail=detail)))

    def start(self) -> None:
        self._thread.start()

    def join(self) -> None:
        self._thread.join(5.0)
        if self.periods_s:
            ms = sorted(p * 1e3 for p in self.periods_s)
            self.context.log.info("control loop period: median %.3f ms, p99 %.3f ms, %d cycles "
                                  "missed", ms[len(ms) // 2], ms[int(len(ms) * 0.99)],
                                  self.missed)

    def _loop(self) -> None:
        context, keys, clock = self.context, self.context.keys, self.context.clock
        stamper = context.stamper
        make_current_thread_realtime(context.config.realtime_priority, "control loop",
                                     context.log)
        next_s = time.monotonic()
        last_s = None
        try:
            while not context.stop.is_set():
                now_s = clock.now_s()
                for kind, detail in take_newest(self.controller, self._encoder(),
                                                self._errors(), now_s, self._ignored):
                    self.event(kind, detail)
                command = self.controller.step(now_s)
                pan_deg = self.controller.pan_deg
                if command.event is not None:
                    self.event(*command.event)
                _, seq = stamper.next(keys.world_cmd_pan)
                self._command.put(encode(PanCommand(stamp_s=now_s, seq=seq,
                                                    increment_deg=command.increment_deg)))
                _, seq = stamper.next(keys.head_record)
                self._record.put(encode(head_record(command, pan_deg, now_s, seq)))
                tick_s = time.monotonic()
                if last_s is not None:
                    self.periods_s.append(tick_s - last_s)
                last_s = tick_s
                next_s += self.period_s
                lag = next_s - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
                elif lag < -self.period_s:  # a whole cycle late: count it, do not burst
                    self.missed += int(-lag / self.period_s)
                    next_s = time.monotonic()
        except Exception:
            context.log.exception("control loop failed; stopping")
            context.stop.set()


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Control the head until SIGTERM/SIGINT."""

    def setup(context: ServiceContext) -> None:
        service = HeadService(context)
        context.at_stop(service.join)
        service.start()
        log.info("K_C %.3g, %.0f Hz, holding after %.0f ms without a visual error",
                 config.head.K_C, config.head.rate_hz, config.head.hold_after_s * 1e3)

    return run_service(NAME, config, setup, log=log)


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
