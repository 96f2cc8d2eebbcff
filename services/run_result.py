"""A run's result, from its streams: what `fixlab run` prints live and `fixlab analyze`
prints from a session (neither Zenoh nor SAPIEN needed: this module reads sessions through
services/sessions.py)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from analysis import predictive
from analysis.bounds import limit_deg, ramp_error_deg
from analysis.model import closed_loop_response, model_loop, ramp_error_per_velocity_s
from analysis.predictive import Predictor
from analysis.summary import RunSummary, summarize_run
from protocol.config import HeadConfig, ServiceConfig
from protocol.messages import (
    CHANGING_KINDS,
    FixationModel,
    MotionPlan,
    SessionInfo,
    SessionTiming,
)
from services.outcome import Problem, WorldTiming, timing_notes
from services.sessions import (
    Stream,
    record_config,
    record_details,
    recorded_config,
    session_streams,
    summary_path,
)
from services.timing import describe_timing


class RunError(RuntimeError):
    """The run could not start (exit 2) or failed (exit 1); the message says why. A run that
    went to its end but did not measure what it claims carries what it did measure.
    `refused`: the lab refused the run as asked (typed from the services' replies, never
    read from the message); `busy`: refused only for now (another motion is running)."""

    def __init__(self, message: str, exit_code: int, result: RunResult | None = None,
                 problems: tuple[Problem, ...] = (), *, refused: bool = False,
                 busy: bool = False) -> None:
        super().__init__(message)
        self.exit_code = exit_code
        self.result = result
        self.problems = problems
        self.refused = refused
        self.busy = busy
        self.notes: list[str] = []  # said after the reason (what became of the session)


@dataclass(frozen=True, slots=True)
class RunResult:
    """A run that went to its end, in either engine: what it measured, and how the engine
    judged it (`outcome` "completed" or "failed", with its reason and problems; from a
    session alone, "completed")."""

    plan: MotionPlan
    summary: RunSummary
    model: FixationModel
    model_source: str
    focal_mm: float
    fov_limit_deg: float
    session: SessionInfo | None = None
    world: WorldTiming | None = None  # live runs: what the world's timing was in the motion
    timing: SessionTiming | None = None  # the loops' and hops' timing in the motion
    outcome: str = "completed"
    reason: str = ""
    problems: tuple[Problem, ...] = ()
    notes: tuple[str, ...] = ()  # what became of the session, said after the reason
    law: str = "p"  # the control law the run ran under, whose model the summary compares with
    predictor: Predictor | None = None  # the predictive law's parameters (law "predictive")

    @property
    def lost(self) -> bool:
        """The head stopped tracking during the experiment motion (its record says so)."""
        return self.summary.lost

    @property
    def max_visual_error_deg(self) -> float:
        """The largest visual error the head recorded during the experiment motion."""
        return self.summary.max_visual_error_deg


def run_law(law: str, head: HeadConfig) -> tuple[str, Predictor | None]:
    """(law, its parameters) for a RunResult: a run under `law`, the head configured with
    `head` (the predictive law's estimator and gains; the P law's K_C is the model's)."""
    return law, Predictor.from_head(head) if law == "predictive" else None


def head_law(record_json: str | bytes, asked: str | None = None
             ) -> tuple[str, Predictor | None]:
    """run_law from the head controller's config record (its config/head-controller
    answer): the law `asked` of the run, else the one the head says it runs now."""
    running = record_details(record_json).get("law")
    head = record_config(record_json).head
    return run_law(asked or (running if isinstance(running, str) else head.law), head)


def summarize_streams(plan: MotionPlan, started: float, truth: Stream, record: Stream,
                      model: FixationModel, model_source: str, focal_mm: float, *,
                      law: tuple[str, Predictor | None] = ("p", None)) -> RunResult:
    """The run's summary from the ground truth and the head's record, under `law`
    (run_law). `started` is when the motion began on the clock the streams' receive times
    are on (this client's live, the recorder's offline)."""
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
                     focal_mm=focal_mm, fov_limit_deg=limit_deg(focal_mm, optics, 1.0),
                     law=law[0], predictor=law[1])


def analyze_session(path: Path) -> RunResult:
    """What `fixlab run` printed, from a recorded session alone: compared with the model of
    the law the session's run ran under (session_analysis.session_law)."""
    from services.session_analysis import law_predictor, session_law  # (it imports plans)

    streams = session_streams(path)
    config = recorded_config(streams.recorded, "analysis")
    model, source = ServiceConfig().model, "the paper's model"
    if config is not None:
        model, source = config.model, "the analysis service's model when the session was recorded"
    law = session_law(streams.recorded)
    result = summarize_streams(
        streams.plan, streams.started_s, streams.truth, streams.record, model, source,
        streams.focal_mm,
        law=(law, law_predictor(streams.recorded) if law == "predictive" else None))
    result = dataclasses.replace(result, timing=streams.recorded.timing)
    summary = summary_path(path)
    if summary.exists():
        result = dataclasses.replace(result, session=msgspec.json.decode(
            summary.read_bytes(), type=SessionInfo))
    return result


def _listed(values: list[float] | None) -> str:
    return ", ".join(f"{v:g}" for v in values or [])


def changing_motion(plan: MotionPlan) -> str:
    """A motion that changes during the run, as its plan describes it."""
    p = plan
    if p.kind == "steps":
        return (f"amplitude steps {_listed(p.amplitudes_deg)} deg at a period of {p.period_s:g} "
                f"s, {p.cycles} cycle{'' if p.cycles == 1 else 's'} each")
    if p.kind == "chirp":
        return (f"chirp {p.amplitude_deg:g} deg from {p.f0_hz:g} to {p.f1_hz:g} Hz over "
                f"{p.reference_s or 0:.2f} s")
    if p.kind == "ramps":
        return (f"ramps at {_listed(p.velocities_dps)} deg/s, one {p.arc_deg:g} deg leg each, "
                "back and forth")
    frequencies = [round(f, 3) for f in p.frequencies_hz or []]
    return (f"manoeuvre (seed {p.seed}) within {p.amplitude_deg:g} deg over "
            f"{p.reference_s or 0:.2f} s, at {_listed(frequencies)} Hz")


def predicted_response(result: RunResult, freq_hz: float) -> tuple[complex, str]:
    """The camera's response at `freq_hz` the model of the run's law predicts, and whose
    prediction it is: the paper's G(s), or the predictive law's sampled-data loop (in the
    model's own loop timing, analysis.model.model_loop, as the bounds are)."""
    m = result.model
    if result.predictor is not None:
        return (complex(predictive.closed_loop_response(m, result.predictor, freq_hz,
                                                        model_loop(m))),
                "the predictive law's model")
    return complex(closed_loop_response(m, freq_hz)), "G(s)"


def predicted_ramp(result: RunResult, velocity_dps: float) -> str:
    """What the model of the run's law predicts of a ramp's error, as report() says it."""
    m = result.model
    if result.predictor is not None:
        loop = model_loop(m)
        steady_s = predictive.ramp_error_per_velocity_s(m, result.predictor, loop)
        turn_deg = predictive.ramp_error_deg(m, result.predictor, velocity_dps, loop)
        return (f"the predictive law's model: {steady_s:.4f} s steady, {turn_deg:.3f} deg "
                "at the turn")
    return (f"the paper's v T/K: {ramp_error_per_velocity_s(m):.4f} s, "
            f"{ramp_error_deg(m, velocity_dps):.3f} deg")


def _under(result: RunResult) -> str:
    return "" if result.law == "p" else f", {result.law} law"


def report(result: RunResult) -> str:
    """The summary as a user reads it."""
    p, s = result.plan, result.summary
    lines = []
    if p.kind in CHANGING_KINDS:
        lines += [f"{changing_motion(p)}, at {result.focal_mm:g} mm and {p.radius_m:g} m",
                  "  (a motion that changes during the run: no gain, phase or steady error)"]
    elif p.kind == "sinusoid" and (s.gain is None or s.phase_deg is None):
        lines.append(f"sinusoid {p.amplitude_deg:g} deg, period {p.period_s:g} s: no gain or "
                     "phase (the ground truth gives none)")
    elif p.kind == "sinusoid":
        assert p.period_s and s.gain is not None and s.phase_deg is not None
        g, by = predicted_response(result, 1.0 / p.period_s)
        lines += [
            f"sinusoid {p.amplitude_deg:g} deg, period {p.period_s:g} s, {p.cycles} cycles, at "
            f"{result.focal_mm:g} mm and {p.radius_m:g} m{_under(result)}",
            f"  camera gain against the target   {s.gain:.3f}   ({by} predicts {abs(g):.3f})",
            f"  camera phase against the target  {s.phase_deg:.1f} deg   ({by} predicts "
            f"{math.degrees(math.atan2(g.imag, g.real)):.1f} deg)",
        ]
    else:
        assert p.velocity_dps is not None
        steady = ", ".join(f"{e:+.3f}" for e in s.steady_errors_deg) or "none found"
        lines += [
            f"ramp {p.velocity_dps:g} deg/s over {p.arc_deg:g} deg, forward and back, at "
            f"{result.focal_mm:g} mm and {p.radius_m:g} m{_under(result)}",
            f"  steady-state visual error        {steady} deg (forward, back)",
            "  per unit velocity                "
            + (f"{s.steady_error_per_velocity_s:.4f} s" if s.steady_error_per_velocity_s
               else "-") + f"   ({predicted_ramp(result, p.velocity_dps)})",
        ]
    if not s.acquired:
        lines.append("  THE TARGET WAS NEVER ACQUIRED: nothing here measures tracking")
    lines += [
        f"  largest visual error             {s.max_visual_error_deg:.3f} deg   (FOV/2 at "
        f"{result.focal_mm:g} mm: {result.fov_limit_deg:.3f} deg)",
        "  target lost                      "
        + (f"YES, {s.lost_at_s:.2f} s into the motion; the longest stretch not tracking "
           f"{s.longest_not_tracking_s:.2f} s" if s.lost else "no"),
        f"  (predictions from {result.model_source})",
    ]
    if result.world is not None:
        lines.append(f"  world during the motion           {result.world}")
    if result.timing is not None:
        lines.append(f"  timing                           {describe_timing(result.timing)}")
        lines += [f"  NOTE: {note}" for note in timing_notes(result.timing)]
    if result.session is not None:
        info = result.session
        gaps = sum(info.gaps.values())
        lines.append(f"  session {info.name} ({info.state}): "
                     f"{sum(info.message_counts.values())} messages, "
                     + (f"GAPS: {info.gaps}" if gaps else "no gaps"))
    return "\n".join(lines)
