"""The target-robot service: moves the target on its arc for an experiment.

`<prefix>/target/motion?kind=sinusoid;amplitude_deg=1;period_s=1[;cycles=4]` or
`?kind=ramp;velocity_dps=10[;arc_deg=20]` (optional `radius_m`) checks the motion against the
arm's limits and replies with its MotionPlan when it starts, or with an error saying why not
(refused, or another motion is running). `<prefix>/target/stop` brakes a running motion to
rest. While a motion runs, a 250 Hz control loop streams ruckig's arc setpoints to the world;
at all times the robot logs its target pose at 50 Hz on its own clock (`target/pose`), and
says when a motion starts and ends (`target/status`).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Sequence

from protocol.config import ServiceConfig
from protocol.messages import MotionStatus
from services.realtime import make_current_thread_realtime, render_priority
from services.runner import ServiceContext, run_service, service_main, service_parser
from services.target_robot.core import (
    CONTROL_RATE_HZ,
    RAMP_RADIUS_M,
    SINUSOID_RADIUS_M,
    RobotCore,
    RobotLoop,
)
from sim.scene import FixationScene

NAME = "target-robot"
# Behind real time by more than this, the control loop stops catching up (a burst of
# setpoints the world would refuse) and the running motion is that late.
STALL_GIVE_UP_S = 0.1


class TargetRobot:
    """The control loop's thread and timing around the robot's core (RobotLoop)."""

    def __init__(self, context: ServiceContext) -> None:
        self.context = context
        scene = FixationScene()  # the robot's own kinematic model, for its IK
        # The arm the world carries (world.arm_limit_scale), as the virtual lab's robot has.
        self.core = RobotCore(lambda arc, radius, q0: scene.solve_arc(arc, radius,
                                                                      initial_q=q0),
                              limit_scale=context.config.world.arm_limit_scale)
        self.loop = RobotLoop(context, context.keys, self.core, context.clock.now_s,
                              said=self._log, lock=threading.Lock())
        self._thread = threading.Thread(target=self._loop, name="control", daemon=True)

    def _log(self, status: MotionStatus) -> None:
        self.context.log.info("motion %s (%s): %s", status.state, status.kind, status.detail)

    def start(self) -> None:
        self._thread.start()

    def join(self) -> None:
        self._thread.join(5.0)

    def _loop(self) -> None:
        context = self.context
        # The setpoints drive the world's arm: the plant's tier, below the loops, as the
        # world's render thread (a stall here stretches the motion).
        make_current_thread_realtime(render_priority(context.config.realtime_priority),
                                     "control loop", context.log)
        dt = 1.0 / CONTROL_RATE_HZ
        next_s = time.monotonic()
        try:
            while not context.stop.is_set():
                self.loop.cycle(context.clock.now_s())
                next_s += dt
                lag = next_s - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
                elif lag < -STALL_GIVE_UP_S:  # (the trajectory runs late: the run fails)
                    self.loop.fell_behind(-lag)
                    next_s = time.monotonic()
        except Exception:
            context.log.exception("control loop failed; stopping")
            context.stop.set()


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Serve experiment requests until SIGTERM/SIGINT."""

    def setup(context: ServiceContext) -> None:
        robot = TargetRobot(context)
        for radius in (SINUSOID_RADIUS_M, RAMP_RADIUS_M):  # ready before the first request
            robot.core.arm(radius)
        context.at_stop(robot.join)
        robot.start()

    return run_service(NAME, config, setup, log=log)


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
