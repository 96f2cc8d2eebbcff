"""The zoom-controller service: keeps the target as large as it can without losing it.

Idle until a run asks: `<prefix>/zoom/auto?margin=M[;focal_mm=F]` starts it (the run's
focal length to start from), `?off=1` stops it; both reply with its ZoomControlStatus. While
active, ten times a second it estimates the target motion from the head's record and zooms
through `head/zoom` (services/zoom_control/core.py), saying what it decided on
`zoom/status`. It uses the analysis service's model (asked every few seconds; the
configuration's until one answers).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Sequence

from protocol.codec import DecodeError, decode
from protocol.config import ServiceConfig
from protocol.messages import ModelReply
from services.params import QueryError
from services.runner import ServiceContext, run_service, service_main, service_parser
from services.zoom_control.core import CYCLE_S, ZoomLoop

NAME = "zoom-controller"
MODEL_EVERY_S = 5.0


class ZoomController:
    """The decision loop's thread around the controller's core (ZoomLoop)."""

    def __init__(self, context: ServiceContext) -> None:
        self.context = context
        config = context.config
        self.loop = ZoomLoop(context, context.keys, config.model, config.optics,
                             config.world.focal_mm, lock=threading.Lock(),
                             zoom_range_s=config.world.zoom_range_s,
                             said=lambda problem: context.refusal("head/zoom", problem))
        self._thread = threading.Thread(target=self._run, name="zoom", daemon=True)
        self._model_asked_s = -MODEL_EVERY_S

    def start(self) -> None:
        self._thread.start()

    def join(self) -> None:
        self._thread.join(5.0)

    def _refresh_model(self) -> None:
        """The analysis service's model, when it answers (off the query callbacks)."""
        self._model_asked_s = time.monotonic()
        try:
            reply = decode(self.context.ask(self.context.keys.analysis_model, {}), ModelReply)
        except (QueryError, DecodeError):
            return  # none answers: the model in use stays
        if reply.model != self.loop.model:
            self.context.log.info("model from the analysis service: %s", reply.model.source)
            self.loop.model = reply.model

    def _run(self) -> None:
        context = self.context
        next_s = time.monotonic()
        try:
            while not context.stop.is_set():
                if time.monotonic() - self._model_asked_s > MODEL_EVERY_S:
                    self._refresh_model()
                self.loop.cycle(context.clock.now_s())  # (a zoom the head refused: said)
                next_s += CYCLE_S
                if context.stop.wait(max(0.0, next_s - time.monotonic())):
                    return
                if time.monotonic() - next_s > 1.0:
                    next_s = time.monotonic()
        except Exception:
            context.log.exception("zoom loop failed; stopping")
            context.stop.set()


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Serve zoom/auto until SIGTERM/SIGINT."""

    def setup(context: ServiceContext) -> None:
        controller = ZoomController(context)
        context.at_stop(controller.join)
        controller.start()

    return run_service(NAME, config, setup, log=log)


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
