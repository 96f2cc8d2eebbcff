"""The vision server: finds the target in every camera field and publishes the visual error
after the paper's pipeline delay.

A field's arrival is stamped on the vision server's own clock; its exposure is taken to
have begun one exposure time plus the world's stated readout before that (as a frame
grabber knows a field's timing from the video signal). A matcher thread finds the target
(services/vision/core.py) and measures how long that took; a publisher thread sends each
visual error when `latency_s` (default 50 ms, the paper's T_V: integration, digitization,
processing and transport) has passed since its field's exposure began, stamped on the
vision clock. Fields that arrive while the matcher is behind wait in a short queue; beyond
it the oldest is skipped and counted.
"""

from __future__ import annotations

import argparse
import heapq
import logging
import threading
import time
from collections import deque
from collections.abc import Sequence

from protocol.config import ServiceConfig
from protocol.messages import VisionError
from services.bus import Received
from services.realtime import (
    make_current_thread_realtime,
    opencv_on_one_thread,
    render_priority,
    sleep_until,
)
from services.reporting import Throttle, shorten
from services.runner import ServiceContext, run_service, service_main, service_parser
from services.timing import STATUS_PERIOD_S, clock_setting
from services.vision.core import BadField, TargetTracker, VisionLoop
from sim.assets import TARGET_PLATE_M
from sim.render import load_texture

NAME = "vision"
# How long before a visual error is due the publisher stops waiting on the queue and sleeps
# to its time (services.realtime.sleep_until).
PUBLISH_WAKE_EARLY_S = 0.001


class VisionServer:
    """The matcher's and the publisher's threads around the vision core (VisionLoop)."""

    def __init__(self, context: ServiceContext, tracker: TargetTracker) -> None:
        self.context = context
        self.config = context.config.vision
        self._throttle = Throttle()
        self._bad_lock = threading.Lock()
        self._arrived = threading.Event()
        self._due: list[tuple[float, int, VisionError]] = []
        self._due_changed = threading.Condition()
        # Each field is stamped on the vision clock as it arrives (the Zenoh callback).
        self.loop = VisionLoop(context, context.keys, tracker, latency_s=self.config.latency_s,
                               on_arrival=self._arrived.set)
        self._threads = [threading.Thread(target=self._match, name="match", daemon=True),
                         threading.Thread(target=self._publish, name="publish", daemon=True)]

    def bad_field(self, why: str) -> None:
        """Count a field vision could not use, and say so a few times a second."""
        key = self.context.keys.world_field
        self.loop.skip()
        with self._bad_lock:
            self.context.bad_input[key] += 1
            count = self.context.bad_input[key]
            now_s = self.context.clock.now_s()
            say = self._throttle.admit("field", now_s)
            summaries = self._throttle.summaries(now_s)
        if say:
            self.context.log.warning("bad camera field skipped (%d so far): %s", count, why)
        for _, held, span_s in summaries:
            self.context.log.warning("%d more bad camera fields skipped in the last %.1f s "
                                     "(%d so far)", held, span_s, count)

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def join(self) -> None:
        with self._due_changed:
            self._due_changed.notify_all()
        for thread in self._threads:
            thread.join(5.0)
        self.context.log.info("vision processed %d fields, skipped %d, published %d late",
                              self.loop.processed, self.loop.skipped, self.loop.late)

    def _match(self) -> None:
        stop = self.context.stop
        # The matcher is the camera's processing, part of the plant as the world's readout
        # is (its time is within T_V): the render thread's tier, below the loops, above the
        # lab's plain threads. Live zoom campaigns on this 2-core machine: on the plain
        # policy (two), processing p99 19-21 ms and 203-233 fields skipped a campaign; here
        # (eight), p99 1.6-2.5 ms and 0-77 skipped.
        make_current_thread_realtime(render_priority(self.context.config.realtime_priority),
                                     "matcher", self.context.log)
        # Fields that arrive while the matcher is behind wait in a short queue; beyond it
        # the oldest is skipped and counted.
        pending: deque[Received[bytes]] = deque()
        clock = self.context.clock
        status_s = clock.now_s() + STATUS_PERIOD_S
        try:
            while not stop.is_set():
                if clock.now_s() >= status_s:  # said from this thread: no lock on the counts
                    status_s += STATUS_PERIOD_S
                    self.loop.publish_status(clock.now_s(), clock_setting(clock))
                pending.extend(self.loop.fields.all())
                while len(pending) > self.config.queue_fields:
                    pending.popleft()
                    self.loop.skip()
                if not pending:
                    self._arrived.wait(0.1)
                    self._arrived.clear()
                    continue
                arrival = pending.popleft()
                t0 = time.perf_counter()
                try:
                    found = self.loop.find(arrival)
                except BadField as exc:
                    self.bad_field(str(exc))
                    continue
                except Exception as exc:  # one field never stops vision
                    self.context.log.debug("matching a field failed", exc_info=True)
                    self.bad_field(f"matching a field failed: {shorten(exc)}")
                    continue
                message = self.loop.message(found, time.perf_counter() - t0)
                with self._due_changed:
                    heapq.heappush(self._due, (message.stamp_s, message.field_seq, message))
                    self._due_changed.notify()
        except Exception:
            self.context.log.exception("matcher failed; stopping")
            stop.set()

    def _publish(self) -> None:
        # The publication is part of the plant (its time is the loop's T_V): on SCHED_FIFO,
        # and its last millisecond slept and spun (a condition's timed wait woke 0.2-0.4 ms
        # late at the median, 5-10 ms at worst, on this loaded 2-core machine).
        make_current_thread_realtime(self.context.config.realtime_priority, "publisher",
                                     self.context.log)
        stop, clock = self.context.stop, self.context.clock
        try:
            while not stop.is_set():
                with self._due_changed:
                    if not self._due:
                        self._due_changed.wait(0.1)
                        continue
                    wait_s = self._due[0][0] - clock.now_s()
                    if wait_s > PUBLISH_WAKE_EARLY_S:
                        self._due_changed.wait(wait_s - PUBLISH_WAKE_EARLY_S)
                        continue
                sleep_until(time.monotonic() + wait_s)
                with self._due_changed:
                    _, _, message = heapq.heappop(self._due)
                self.loop.publish(message, clock.now_s())
        except Exception:
            self.context.log.exception("publisher failed; stopping")
            stop.set()


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Serve visual errors until SIGTERM/SIGINT."""
    v = config.vision
    opencv_on_one_thread()
    tracker = TargetTracker(load_texture(), TARGET_PLATE_M, config.optics,
                            target_distance_m=v.target_distance_m,
                            score_threshold=v.score_threshold,
                            search_margin_deg=v.search_margin_deg)

    def setup(context: ServiceContext) -> None:
        server = VisionServer(context, tracker)
        context.keep_transport_realtime()
        context.at_stop(server.join)
        server.start()
        log.info("latency %.1f ms from the start of exposure; NCC threshold %.2f",
                 v.latency_s * 1e3, v.score_threshold)

    return run_service(NAME, config, setup, log=log)


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
