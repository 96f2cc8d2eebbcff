"""`fixlab run`: one experiment against the running lab.

It checks the lab's services are alive, sets the zoom through the head controller, asks the
target robot for the motion, follows it (progress on stderr), and summarizes it from the
head's record and the world's ground truth. Each stream is stamped on its sender's clock;
the motion's window on each clock is found from when this client received the stream's
messages (the offset between that clock and this client's), never by assuming the clocks
agree.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from analysis.bounds import limit_deg, ramp_error_deg
from analysis.model import closed_loop_response, ramp_error_per_velocity_s
from analysis.summary import RunSummary, summarize_run
from protocol.codec import DecodeError, decode
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import (
    ErrorReply,
    FixationModel,
    HeadEvent,
    HeadRecord,
    ModelReply,
    MotionPlan,
    MotionStatus,
    TruthSample,
    VisionError,
)
from services.client import AliveWatcher, query

LOOP_SERVICES = ("world", "target-robot", "vision", "head-controller")


class RunError(RuntimeError):
    """The run could not start (exit 2) or failed (exit 1); the message says why."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class _Stream:
    """Samples of one stream with this client's receive times (monotonic)."""

    stamps: list[float] = field(default_factory=list)
    received: list[float] = field(default_factory=list)
    values: list[tuple[Any, ...]] = field(default_factory=list)

    def add(self, stamp: float, *values: Any) -> None:
        self.received.append(time.monotonic())
        self.stamps.append(stamp)
        self.values.append(values)

    def clock_offset_s(self) -> float:
        """Sender's clock minus this client's (the smallest difference: least delayed)."""
        return float(np.min(np.array(self.stamps) - np.array(self.received)))

    def columns(self) -> list[np.ndarray]:
        return [np.array(c) for c in zip(*self.values, strict=True)] if self.values else []


class _Collector:
    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.truth = _Stream()
        self.record = _Stream()
        self.vision_lost = 0
        self.vision_count = 0
        self.focal_seen: float | None = None
        self.status: list[MotionStatus] = []
        self.head_events: list[HeadEvent] = []
        self.malformed = 0
        self._subscribers = [
            session.declare_subscriber(keys.world_truth, self._on_truth),
            session.declare_subscriber(keys.head_record, self._on_record),
            session.declare_subscriber(keys.vision_error, self._on_vision),
            session.declare_subscriber(keys.target_status, self._on_status),
            session.declare_subscriber(keys.head_events, self._on_head_event),
        ]

    def _decode(self, sample: zenoh.Sample, kind: type[Any]) -> Any:
        try:
            return decode(sample.payload.to_bytes(), kind)
        except DecodeError:
            self.malformed += 1
            return None

    def _on_truth(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, TruthSample)
        if m is not None:
            with self.lock:
                self.truth.add(m.stamp_s, m.target_deg, m.pan_deg)

    def _on_record(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, HeadRecord)
        if m is not None:
            with self.lock:
                self.record.add(m.stamp_s, m.pan_deg, m.visual_error_deg, m.tracking)

    def _on_vision(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, VisionError)
        if m is not None:
            with self.lock:
                self.vision_count += 1
                self.vision_lost += m.lost
                self.focal_seen = m.focal_mm

    def _on_status(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, MotionStatus)
        if m is not None:
            with self.lock:
                self.status.append(m)

    def _on_head_event(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, HeadEvent)
        if m is not None:
            with self.lock:
                self.head_events.append(m)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


@dataclass(frozen=True, slots=True)
class RunResult:
    plan: MotionPlan
    summary: RunSummary
    model: FixationModel
    model_source: str
    focal_mm: float
    fov_limit_deg: float


def _model(session: zenoh.Session, keys: Keys) -> tuple[FixationModel, str]:
    for answer in query(session, keys.analysis_model, timeout_s=1.0):
        if answer.ok is not None:
            return decode(answer.ok, ModelReply).model, "the analysis service's model"
    return ServiceConfig().model, "the paper's model (no analysis service answered)"


def _error_text(payload: bytes | None) -> str:
    if payload is None:
        return "no answer"
    try:
        return decode(payload, ErrorReply).error
    except DecodeError:
        return payload.decode(errors="replace")


def run_experiment(session: zenoh.Session, keys: Keys, params: dict[str, str], *,
                   focal_mm: float, progress: bool = True) -> RunResult:
    """Run one motion and summarize it; RunError says why it could not start or failed."""
    watcher = AliveWatcher(session, keys)
    collector = _Collector(session, keys)
    try:
        missing = watcher.wait_for(LOOP_SERVICES, 3.0)
        if missing:
            raise RunError(f"not running: {', '.join(sorted(missing))} (start the lab with "
                           "`fixlab up`)", 2)
        model, model_source = _model(session, keys)
        answers = query(session, f"{keys.head_zoom}?focal_mm={focal_mm!r}", timeout_s=2.0)
        if not answers or answers[0].ok is None:
            raise RunError(f"zoom refused: {_error_text(answers[0].error if answers else None)}",
                           2)
        deadline = time.monotonic() + 3.0
        while collector.focal_seen != focal_mm:  # wait until the fields have the new zoom
            if time.monotonic() > deadline:
                raise RunError(f"the vision server never reported a {focal_mm:g} mm field", 1)
            time.sleep(0.02)
        selector = keys.target_motion + "?" + ";".join(f"{k}={v}" for k, v in params.items())
        answers = query(session, selector, timeout_s=5.0)
        if not answers or answers[0].ok is None:
            raise RunError(f"motion refused: "
                           f"{_error_text(answers[0].error if answers else None)}", 2)
        started = time.monotonic()
        plan = decode(answers[0].ok, MotionPlan)
        _follow(plan, started, watcher, collector, session, keys, progress)
        return _summarize(plan, started, collector, model, model_source, focal_mm)
    finally:
        collector.close()
        watcher.close()


def _follow(plan: MotionPlan, started: float, watcher: AliveWatcher, collector: _Collector,
            session: zenoh.Session, keys: Keys, progress: bool) -> None:
    deadline = started + plan.duration_s + 10.0
    last_line = 0.0
    tty = progress and sys.stderr.isatty()
    try:
        while True:
            now = time.monotonic()
            with collector.lock:
                ended = [s for s in collector.status if s.state in ("finished", "aborted")]
            if ended:
                if ended[-1].state == "aborted":
                    raise RunError(f"the motion was aborted: {ended[-1].detail}", 1)
                break
            gone = set(LOOP_SERVICES) - watcher.alive
            if gone:
                query(session, keys.target_stop, timeout_s=1.0)
                raise RunError(f"run failed: {', '.join(sorted(gone))} stopped "
                               f"{now - started:.1f} s into the run", 1)
            if now > deadline:
                raise RunError("run failed: the target robot never said the motion ended", 1)
            if progress and (tty or now - last_line > 2.0):
                done = min(now - started, plan.duration_s)
                bar = "#" * int(30 * done / plan.duration_s)
                line = f"[{bar:<30}] {done:5.1f} / {plan.duration_s:.1f} s"
                print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr,
                      flush=True)
                last_line = now
            time.sleep(0.1)
    except KeyboardInterrupt:
        query(session, keys.target_stop, timeout_s=1.0)
        raise
    finally:
        if tty:
            print(file=sys.stderr)


def _summarize(plan: MotionPlan, started: float, collector: _Collector, model: FixationModel,
               model_source: str, focal_mm: float) -> RunResult:
    with collector.lock:
        truth, record = collector.truth, collector.record
        if not truth.values or not record.values:
            raise RunError("run failed: no ground truth or head record arrived", 1)
        truth_t, target, truth_pan = (np.array(truth.stamps), *truth.columns())
        record_t, pan, error, tracking = (np.array(record.stamps), *record.columns())
        truth_offset, record_offset = truth.clock_offset_s(), record.clock_offset_s()
    window = (started + plan.motion_start_s, started + plan.motion_end_s)
    summary = summarize_run(
        kind=plan.kind, freq_hz=1.0 / plan.period_s if plan.period_s else None,
        velocity_dps=plan.velocity_dps, truth_t_s=truth_t, truth_target_deg=target,
        truth_pan_deg=truth_pan, record_t_s=record_t, record_pan_deg=pan,
        record_error_deg=error, record_tracking=tracking.astype(bool),
        motion_window_truth_s=(window[0] + truth_offset, window[1] + truth_offset),
        motion_window_record_s=(window[0] + record_offset, window[1] + record_offset),
        cruise_windows_record_s=[(started + a + record_offset, started + b + record_offset)
                                 for a, b in plan.cruise_s])
    optics = ServiceConfig().optics
    return RunResult(plan=plan, summary=summary, model=model, model_source=model_source,
                     focal_mm=focal_mm, fov_limit_deg=limit_deg(focal_mm, optics, 1.0))


def report(result: RunResult) -> str:
    """The summary as a user reads it."""
    p, s, m = result.plan, result.summary, result.model
    lines = []
    if p.kind == "sinusoid":
        assert p.period_s and s.gain is not None and s.phase_deg is not None
        g = complex(closed_loop_response(m, 1.0 / p.period_s))
        lines += [
            f"sinusoid {p.amplitude_deg:g} deg, period {p.period_s:g} s, {p.cycles} cycles, at "
            f"{result.focal_mm:g} mm and {p.radius_m:g} m",
            f"  camera gain against the target   {s.gain:.3f}   (G(s) predicts {abs(g):.3f})",
            f"  camera phase against the target  {s.phase_deg:.1f} deg   (G(s) predicts "
            f"{math.degrees(math.atan2(g.imag, g.real)):.1f} deg)",
        ]
    else:
        assert p.velocity_dps is not None
        steady = ", ".join(f"{e:+.3f}" for e in s.steady_errors_deg) or "none found"
        lines += [
            f"ramp {p.velocity_dps:g} deg/s over {p.arc_deg:g} deg, forward and back, at "
            f"{result.focal_mm:g} mm and {p.radius_m:g} m",
            f"  steady-state visual error        {steady} deg (forward, back)",
            "  per unit velocity                "
            + (f"{s.steady_error_per_velocity_s:.4f} s" if s.steady_error_per_velocity_s
               else "-")
            + f"   (the paper's v T/K: {ramp_error_per_velocity_s(m):.4f} s, "
              f"{ramp_error_deg(m, p.velocity_dps):.3f} deg)",
        ]
    lines += [
        f"  largest visual error             {s.max_visual_error_deg:.3f} deg   (FOV/2 at "
        f"{result.focal_mm:g} mm: {result.fov_limit_deg:.3f} deg)",
        "  target lost                      "
        + (f"YES, {s.lost_at_s:.2f} s into the motion" if s.lost else "no"),
        f"  (predictions from {result.model_source})",
    ]
    return "\n".join(lines)
