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
import json
import logging
import threading
import time
from collections.abc import Sequence

import zenoh

from protocol.codec import encode
from protocol.config import ServiceConfig
from protocol.messages import ArcSetpoint, MotionPlan, MotionStatus, TargetPose
from services.params import only
from services.reporting import shorten
from services.runner import (
    ServiceContext,
    query_params,
    run_service,
    service_main,
    service_parser,
)
from services.target_robot.core import (
    CONTROL_RATE_HZ,
    POSE_LOG_RATE_HZ,
    RAMP_RADIUS_M,
    SINUSOID_RADIUS_M,
    MotionRefused,
    RobotCore,
    motion_plan,
)
from sim.scene import FixationScene

NAME = "target-robot"


class TargetRobot:
    """The control loop and the Zenoh I/O around the robot's core."""

    def __init__(self, context: ServiceContext) -> None:
        self.context = context
        scene = FixationScene()  # the robot's own kinematic model, for its IK
        self.core = RobotCore(lambda arc, radius, q0: scene.solve_arc(arc, radius,
                                                                      initial_q=q0))
        self._lock = threading.Lock()
        keys = context.keys
        self._setpoints = context.declare_publisher(keys.world_cmd_arc)
        self._poses = context.declare_publisher(keys.target_pose)
        self._status = context.declare_publisher(keys.target_status)
        context.declare_queryable(keys.target_motion, self._on_motion)
        context.declare_queryable(keys.target_stop, self._on_stop)
        self._thread = threading.Thread(target=self._loop, name="control", daemon=True)

    def _on_motion(self, query: zenoh.Query) -> None:
        params = query_params(query)
        try:
            with self._lock:
                checked = self.core.start(params)
        except MotionRefused as exc:
            self.context.refusal("target_motion", f"refused motion "
                                 f"{shorten(str(query.selector))}: {shorten(exc, 400)}")
            query.reply_err(encode(exc.reply()))
            return
        stamp_s, seq = self.context.stamper.next(self.context.keys.target_motion)
        plan = motion_plan(checked, stamp_s, seq)
        self.say("started", plan.kind, f"{json.dumps(params)}; {checked.duration_s:.2f} s, the "
                 f"experiment motion from {checked.motion_start_s:.2f} s to "
                 f"{checked.motion_end_s:.2f} s", plan=plan)
        query.reply(self.context.keys.target_motion, encode(plan))

    def _on_stop(self, query: zenoh.Query) -> None:
        only(query_params(query), ())
        with self._lock:
            running = self.core.request_stop()
        detail = "braking the running motion to rest" if running else "no motion was running"
        query.reply(self.context.keys.target_stop,
                    json.dumps({"stopped": running, "detail": detail}))

    def say(self, state: str, kind: str, detail: str, plan: MotionPlan | None = None) -> None:
        self.context.log.info("motion %s (%s): %s", state, kind, detail)
        stamp_s, seq = self.context.stamper.next(self.context.keys.target_status)
        self._status.put(encode(MotionStatus(stamp_s=stamp_s, seq=seq, state=state, kind=kind,
                                             detail=detail, plan=plan)))

    def start(self) -> None:
        self._thread.start()

    def join(self) -> None:
        self._thread.join(5.0)

    def _loop(self) -> None:
        context, keys = self.context, self.context.keys
        dt = 1.0 / CONTROL_RATE_HZ
        log_every = round(CONTROL_RATE_HZ / POSE_LOG_RATE_HZ)
        next_s = time.monotonic()
        tick = 0
        try:
            while not context.stop.is_set():
                with self._lock:
                    point, said = self.core.step()
                    position = self.core.position
                for state, kind, detail in said:
                    self.say(state, kind, detail)
                if point is not None:
                    stamp_s, seq = context.stamper.next(keys.world_cmd_arc)
                    self._setpoints.put(encode(ArcSetpoint(
                        stamp_s=stamp_s, seq=seq, arc_deg=point.arc_deg,
                        radius_m=point.radius_m, velocity_dps=point.velocity_dps)))
                if tick % log_every == 0:
                    stamp_s, seq = context.stamper.next(keys.target_pose)
                    self._poses.put(encode(TargetPose(
                        stamp_s=stamp_s, seq=seq, target_deg=position.arc_deg,
                        radius_m=position.radius_m)))
                tick += 1
                next_s += dt
                lag = next_s - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
                elif lag < -0.1:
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
