"""The head-controller service: closes the fixation loop at 565 Hz on its own clock.

It subscribes to the pan encoder (`world/encoder`) and the visual error (`vision/error`),
sends the pan command (`world/cmd/pan`) every cycle, and publishes the paper's data record
(`head/record`: pan angle, latest visual error and its age, command) at the same rate,
stamped on the head's clock; this record is what the analysis reconstructs the target from.
`head/zoom?focal_mm=F` forwards a zoom to the world, refusing one outside the lens.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import deque
from collections.abc import Sequence

from protocol.config import ServiceConfig
from services.head.core import HeadController, HeadLoop
from services.realtime import lock_memory, make_current_thread_realtime, sleep_until
from services.runner import ServiceContext, run_service, service_main, service_parser
from services.timing import STATUS_PERIOD_S, clock_setting

NAME = "head-controller"


class HeadService:
    """The control loop's thread and timing around the head's core (HeadLoop)."""

    def __init__(self, context: ServiceContext) -> None:
        self.context = context
        head = context.config.head
        self.loop = HeadLoop(context, context.keys, HeadController.from_config(context.config),
                             context.clock.now_s,
                             said=lambda kind, detail: context.log.info("%s: %s", kind, detail),
                             details=context.details)
        self.period_s = 1.0 / head.rate_hz
        # Loop timing, for the shutdown log and the benchmark: the last minute of periods.
        self.periods_s: deque[float] = deque(maxlen=round(head.rate_hz * 60))
        self.clock = clock_setting(context.clock)
        self._thread = threading.Thread(target=self._loop, name="control", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self) -> None:
        self._thread.join(5.0)
        if self.periods_s:
            ms = sorted(p * 1e3 for p in self.periods_s)
            self.context.log.info("control loop period: median %.3f ms, p99 %.3f ms, %d cycles "
                                  "missed", ms[len(ms) // 2], ms[int(len(ms) * 0.99)],
                                  self.loop.missed)

    def _loop(self) -> None:
        context, clock = self.context, self.context.clock
        make_current_thread_realtime(context.config.realtime_priority, "control loop",
                                     context.log)
        next_s = time.monotonic()
        status_s = next_s + STATUS_PERIOD_S
        last_s = None
        try:
            while not context.stop.is_set():
                self.loop.cycle(clock.now_s())
                tick_s = time.monotonic()
                if last_s is not None:
                    self.periods_s.append(tick_s - last_s)
                    self.loop.period.add(tick_s - last_s)
                last_s = tick_s
                if tick_s >= status_s:  # said from this thread: no lock on the counters
                    status_s += STATUS_PERIOD_S
                    self.loop.publish_status(clock.now_s(), self.clock)
                next_s += self.period_s
                lag = next_s - time.monotonic()
                if lag > 0:
                    sleep_until(next_s)
                elif lag < -self.period_s:  # a whole cycle late: count it, do not burst
                    self.loop.missed += int(-lag / self.period_s)
                    next_s = time.monotonic()
        except Exception:
            context.log.exception("control loop failed; stopping")
            context.stop.set()


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Control the head until SIGTERM/SIGINT."""

    if config.lock_memory:
        lock_memory("head controller", log)

    def setup(context: ServiceContext) -> None:
        service = HeadService(context)
        context.keep_transport_realtime()
        context.at_stop(service.join)
        service.start()
        log.info("K_C %.3g, %.0f Hz, holding after %.0f ms without a visual error",
                 config.head.K_C, config.head.rate_hz, config.head.hold_after_s * 1e3)

    return run_service(NAME, config, setup, log=log)


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
