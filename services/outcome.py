"""Whether a run measured what it claims: the checks that decide a run's outcome.

fixlab is a measuring instrument, so a run whose loop did not do what the run claims (the
target never acquired, the world behind real time or dropping fields, the recording lost or
closed by someone else, the router gone, the zoom controller it ran with not zooming) ends
failed with its reason, never "completed".
Pure: each check takes what was observed and returns the problems it found, as sentences
for the user (an empty list: nothing wrong).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise

from protocol.keys import Keys
from protocol.messages import (
    HeadEvent,
    MotionStatus,
    SessionInfo,
    SessionTiming,
    WorldStatus,
    ZoomControlStatus,
)
from services.timing import world_window


@dataclass(frozen=True, slots=True, kw_only=True)
class RunLimits:
    """What a run's world must hold for the run to count. A world step that starts more
    than 50 ms late is a slip (world time jumps): one slip in the motion is a plant that
    stalled for a twentieth of a second, which no model of the loop describes. A dropped
    field is a visual error the head never got; a few in a hundred change nothing the
    identification can see, more do."""

    min_real_time_factor: float = 0.98
    max_slips: int = 0
    max_fields_dropped_fraction: float = 0.02
    # How old the world's newest status may be before a run (it comes once a second).
    status_max_age_s: float = 2.5
    # How long a run waits for a world behind real time to catch up before refusing.
    catch_up_s: float = 5.0
    # The timing the model assumes (a note when a run's left it, not a failure: the run
    # measured the loop it had, and the note says how that loop differed). The head's cycle
    # is 1/565 s; a p99 more than 0.5 ms longer is a control loop that no longer samples at
    # the rate the discrete model has (issue 14's bound).
    max_head_period_p99_s: float = 0.00227
    # T_V (50 ms) holds 1.8 ms of transport, and the head takes a visual error up to one
    # cycle (1.77 ms) after it came: a hop's p99 past 5 ms puts one error in a hundred
    # a few ms later than the model's delay (the same bound for the command and the field).
    max_hop_p99_s: float = 0.005
    # The zoom controller decides ten times a second: a run zoomed by it whose decisions
    # stopped for longer than this (ten of them) ran at a focal length nobody chose.
    max_zoom_silence_s: float = 1.0


DEFAULT_LIMITS = RunLimits()


@dataclass(frozen=True, slots=True)
class Problem:
    """One reason a run did not measure what it claims. `kind` says what failed: "timing"
    (the world behind real time, the zoom controller's decisions stalled: worth one retry on
    a loaded machine), "acquisition", "recording", "motion", "zoom", "law"."""

    kind: str
    text: str

    def __str__(self) -> str:
        return self.text


def describe(problems: list[Problem]) -> str:
    return "; ".join(p.text for p in problems)


@dataclass(frozen=True, slots=True)
class WorldTiming:
    """What the world did between two of its status messages."""

    renderer: str
    renderer_reason: str
    real_time_factor: float
    slips: int
    fields: int  # published
    fields_dropped: int
    refused: dict[str, int] = dataclasses.field(default_factory=dict)  # commands, by kind

    @classmethod
    def between(cls, first: WorldStatus, last: WorldStatus) -> WorldTiming:
        real_time_factor, slips, fields, dropped = world_window(first, last)
        return cls(renderer=last.renderer, renderer_reason=last.renderer_reason,
                   real_time_factor=real_time_factor, slips=slips, fields=fields,
                   fields_dropped=dropped, refused=commands_refused(first, last))

    def __str__(self) -> str:
        return (f"renderer {self.renderer} ({self.renderer_reason}), real-time factor "
                f"{self.real_time_factor:.3f}, {self.slips} slips, {self.fields_dropped} of "
                f"{self.fields + self.fields_dropped} fields dropped")


def timing_notes(timing: SessionTiming, limits: RunLimits = DEFAULT_LIMITS) -> list[str]:
    """Where a run's timing (the session's fixlab.timing) left what the model assumes:
    notes, never failures (world_run_problems fails a world that fell behind)."""
    notes = []
    period = timing.head_period
    if period is not None and period.p99_ms > limits.max_head_period_p99_s * 1e3:
        notes.append(f"the head's control period reached {period.p99_ms:.2f} ms at p99 (the "
                     f"model assumes at most {limits.max_head_period_p99_s * 1e3:.2f} ms)")
    if timing.head_missed:
        notes.append(f"the head missed {timing.head_missed} control cycles")
    if timing.vision_late:
        notes.append(f"vision published {timing.vision_late} visual errors late (past the "
                     "pipeline delay the model assumes)")
    if timing.pan_saturated_s:
        notes.append(f"the pan motor was at its velocity or acceleration limit for "
                     f"{timing.pan_saturated_s * 1e3:.0f} ms of the motion (the linear model "
                     "describes a motor that never saturates)")
    for name, hop in timing.hops.items():
        if hop.latency is not None and hop.latency.p99_ms > limits.max_hop_p99_s * 1e3:
            notes.append(f"{name.replace('_', ' ')} took {hop.latency.p99_ms:.1f} ms at p99 "
                         f"(the model assumes at most {limits.max_hop_p99_s * 1e3:g} ms)")
    return notes


def vision_run_problems(timing: SessionTiming, limits: RunLimits = DEFAULT_LIMITS
                        ) -> list[Problem]:
    """Whether vision turned the motion's fields into visual errors: a field it skipped
    (its matcher behind, or a field it could not use) is a visual error the head never
    got, held to the bound of the world's dropped fields."""
    skipped, fields = timing.vision_skipped or 0, timing.vision_fields or 0
    total = fields + skipped
    if total > 0 and skipped / total > limits.max_fields_dropped_fraction:
        return [Problem("timing", f"vision skipped {skipped} of the {total} camera fields "
                        f"that reached it during the run ({100 * skipped / total:.1f} %, at "
                        f"most {100 * limits.max_fields_dropped_fraction:g} % allowed): its "
                        "matcher fell behind, or fields came it could not use")]
    return []


def world_ready_problems(status: WorldStatus | None, limits: RunLimits = DEFAULT_LIMITS
                         ) -> list[Problem]:
    """Why the world cannot start a run now (its newest status)."""
    if status is None:
        return [Problem("timing", "the world sends no status on world/status (is it an "
                                  "older world service?)")]
    if status.window_real_time_factor < limits.min_real_time_factor:
        return [Problem("timing", f"the world is behind real time: real-time factor "
                        f"{status.window_real_time_factor:.3f} over the last "
                        f"{status.window_s:.1f} s (at least {limits.min_real_time_factor:g} "
                        f"needed; renderer {status.renderer}, {status.render_ms_p50:.1f} ms "
                        "a field)")]
    return []


def world_run_problems(timing: WorldTiming | None, limits: RunLimits = DEFAULT_LIMITS
                       ) -> list[Problem]:
    """What went wrong in the world during the run (None: it sent no status then)."""
    if timing is None:
        return [Problem("timing", "the world sent no status during the run: its timing is "
                                  "unknown")]
    problems = []
    if timing.real_time_factor < limits.min_real_time_factor:
        problems.append(Problem("timing", f"the world fell behind real time: real-time factor "
                                f"{timing.real_time_factor:.3f} during the run (at least "
                                f"{limits.min_real_time_factor:g} needed)"))
    if timing.slips > limits.max_slips:
        problems.append(Problem("timing", f"the world's physics slipped {timing.slips} times "
                                "during the run (a step more than 50 ms late: world time "
                                "jumped)"))
    total = timing.fields + timing.fields_dropped
    if total > 0 and timing.fields_dropped / total > limits.max_fields_dropped_fraction:
        problems.append(Problem("timing", f"the world dropped {timing.fields_dropped} of "
                                f"{total} camera fields during the run "
                                f"({100 * timing.fields_dropped / total:.1f} %, at most "
                                f"{100 * limits.max_fields_dropped_fraction:g} % allowed)"))
    return problems + refusal_problems(timing.refused)


def commands_refused(first: WorldStatus, last: WorldStatus) -> dict[str, int]:
    """The commands the world refused between two of its status messages, by kind."""
    return {kind: n - first.refused.get(kind, 0) for kind, n in last.refused.items()
            if n > first.refused.get(kind, 0)}


# What a refused command of each kind leaves undone.
REFUSED_MEANS = {"arc": "of the target robot's arc setpoints: the target did not move as "
                        "planned",
                 "pan": "of the head's pan commands: the pan did not do what the loop asked",
                 "zoom": "zoom commands: the lens did not do what the run asked"}


def refusal_problems(refused: Mapping[str, int]) -> list[Problem]:
    """A run in which the world refused commands (beyond the arm's reach or rates, the
    lens, the motor; a flood or a second sender) did not carry out what it planned, in
    either engine (`refused`: by kind, during the motion; commands_refused)."""
    return [Problem("refused", f"the world refused {n} {REFUSED_MEANS.get(kind, kind)} "
                               "(world/events says why)")
            for kind, n in sorted(refused.items()) if n > 0]


def acquisition_problems(acquired: bool) -> list[Problem]:
    """A run whose head never tracked the target during the motion measured no tracking
    (`acquired`: analysis.summary.acquired, from the head's record)."""
    if not acquired:
        return [Problem("acquisition", "the target was never acquired: the head did not "
                        "track it at any time in the motion, so the run measured no tracking")]
    return []


def motion_problems(ended: MotionStatus | None) -> list[Problem]:
    """Whether the robot carried the motion out: `ended` is its word that the motion
    ended (target/status "finished" or "aborted"), None when none came in time."""
    if ended is None:
        return [Problem("motion", "the target robot never said the motion ended")]
    if ended.state == "aborted":
        return [Problem("motion", f"the motion was aborted: {ended.detail}")]
    if ended.stalled_s > 0:  # (a loaded machine: worth a retry)
        return [Problem("timing", f"the target robot's control loop fell "
                        f"{ended.stalled_s * 1e3:.0f} ms behind real time in the motion: the "
                        "target moved that much later than planned")]
    return []


def zoom_problems(decisions: Sequence[tuple[float, ZoomControlStatus]], began_s: float,
                  over_s: float, limits: RunLimits = DEFAULT_LIMITS) -> list[Problem]:
    """Whether the zoom controller a run asked for zoomed through its motion, from
    `began_s` to `over_s`: its decisions (zoom/status) with their arrival times on the same
    clock. It must have decided all along (no silence over limits.max_zoom_silence_s, the
    motion's ends included) and every zoom it decided must have been carried out."""
    during = [(t, d) for t, d in decisions if began_s <= t <= over_s and d.active]
    if not during:
        return [Problem("zoom", "the zoom controller decided nothing during the motion (no "
                        "active zoom/status): the run did not zoom as it claims")]
    problems = []
    # When it decided, on its own clock (a decision heard late was not made late), put on
    # the arrivals' clock by the least delayed of them.
    to_arrival_s = min(t - d.stamp_s for t, d in during)
    decided_s = [began_s, *(d.stamp_s + to_arrival_s for _, d in during), over_s]
    silence_s, after_s = max((b - a, a) for a, b in pairwise(decided_s))
    if silence_s > limits.max_zoom_silence_s:  # (load starving it: worth a retry)
        problems.append(Problem("timing", f"the zoom controller decided nothing for "
                                f"{silence_s:.2f} s from {after_s - began_s:.1f} s into the "
                                f"motion (it decides every 0.1 s; at most "
                                f"{limits.max_zoom_silence_s:g} s allowed)"))
    last = during[-1][1]
    if last.failed:
        problems.append(Problem("zoom", f"{last.failed} of the zoom controller's zooms were "
                                f"refused or not answered in time by the head (the last: "
                                f"{last.failure}): the focal length was not known to be the "
                                "one it decided"))
    return problems


def lens_and_law_problems(fields_mm: Sequence[tuple[float, float]],
                          head_events: Sequence[tuple[float, HeadEvent]], began_s: float,
                          over_s: float, focal_mm: float, *, zoomed: bool) -> list[Problem]:
    """Whether the run's motion was seen at the focal length and under the law the run
    claims: `fields_mm` is each visual error's focal length and `head_events` the head's
    events, with their arrival times on the clock of `began_s` and `over_s` (the motion).
    A fixed-zoom run (not `zoomed`) whose fields came at another focal length (a zoom
    controller left running, another client's zoom) measured another lens; a law changed
    during the motion measured two loops."""
    problems = []
    if not zoomed:
        other = [f for t, f in fields_mm if began_s <= t <= over_s and f != focal_mm]
        if other:
            problems.append(Problem("zoom", f"{len(other)} of the motion's camera fields "
                                    f"came at another focal length than the run's {focal_mm:g}"
                                    f" mm ({min(other):.4g}-{max(other):.4g} mm: a zoom "
                                    "controller or another client zoomed the lens)"))
    changed = [e.detail for t, e in head_events if began_s <= t <= over_s and e.kind == "law"]
    if changed:
        problems.append(Problem("law", f"the head's control law changed during the motion "
                                f"({'; '.join(changed)}): the run measured more than one "
                                "loop"))
    return problems


def followed_problems(*, world: WorldTiming | None, timing: SessionTiming,
                      zoom_decisions: Sequence[tuple[float, ZoomControlStatus]] | None,
                      fields_mm: Sequence[tuple[float, float]],
                      head_events: Sequence[tuple[float, HeadEvent]], began_s: float,
                      over_s: float, focal_mm: float, limits: RunLimits = DEFAULT_LIMITS
                      ) -> list[Problem]:
    """What an engine saw of the lab in a motion it followed, judged the same in both: the
    world's timing and refusals (world_run_problems), vision's skipped fields, the zoom
    controller's decisions (`zoom_decisions`, None: the run did not zoom), and the lens and
    the law the motion was seen under; arrivals on the clock of `began_s` and `over_s`."""
    problems = world_run_problems(world, limits) + vision_run_problems(timing, limits)
    if zoom_decisions is not None:
        problems += zoom_problems(zoom_decisions, began_s, over_s, limits)
    return problems + lens_and_law_problems(fields_mm, head_events, began_s, over_s, focal_mm,
                                            zoomed=zoom_decisions is not None)


def judge(acquired: bool, ended: MotionStatus | None, observed: list[Problem]
          ) -> list[Problem]:
    """The one verdict on a run that went to its end, in either engine: the head's record
    (`acquired`), the robot's word on the motion, and what the engine itself observed of
    the lab while it ran (the world's timing, the recording: world_run_problems,
    recording_problems; none in virtual time, which cannot fall behind)."""
    return [*acquisition_problems(acquired), *motion_problems(ended), *observed]


def recording_problems(name: str, ended: SessionInfo | None, *, recorder_alive: bool
                       ) -> list[Problem]:
    """Whether the run's session `name` was still recording when the run ended: `ended` is
    the recorder's word that it ended (recorder/status), if one came (session_problems
    judges the session as it was closed)."""
    if ended is not None:
        why = f": {ended.reason}" if ended.reason else ""
        return [Problem("recording", f"the recording ended before the run did: session "
                        f"{name} was closed {ended.state}{why}")]
    if not recorder_alive:
        return [Problem("recording", f"the recorder stopped during the run: session {name} "
                        "is lost or unclosed (`fixlab repair` may recover it)")]
    return []


def data_keys(keys: Keys) -> dict[str, str]:
    """The streams a run is measured by, by what they are: the head controller's record
    (the paper's data) and the world's ground truth (what `fixlab run`, validate and the
    tests compare it with). Only these must be whole: a camera field stream is recorded
    sparse by design (every n-th field, or none), and the fields the world dropped are
    judged by world_run_problems."""
    return {keys.head_record: "the head's record", keys.world_truth: "the world's truth"}


def stream_problems(info: SessionInfo, keys: Keys) -> list[Problem]:
    """Whether a session's data streams (data_keys) are whole: no gaps (a message sent that
    never arrived), no sequence resets (a sender that restarted, or another sender)."""
    problems = []
    for key, what in data_keys(keys).items():
        gaps, resets = info.gaps.get(key, 0), info.seq_resets.get(key, 0)
        if gaps > 0:
            problems.append(Problem("recording", f"{what} has gaps: session {info.name} "
                                    f"misses {gaps} messages of {key}"))
        if resets > 0:
            problems.append(Problem("recording", f"{what} is not one stream: session "
                                    f"{info.name} counted {resets} sequence resets on {key} "
                                    "(a sender that restarted, or a second sender)"))
    return problems


def session_problems(info: SessionInfo, keys: Keys, *, closed_as: str = "completed"
                     ) -> list[Problem]:
    """Whether the run's session recorded what the run claims, by the recorder's word as
    it closed it (`info`, the SessionInfo it answered, or read back from the session): it
    ended as the run closed it (`closed_as`; a recorder that ended it failed itself, a
    write that failed, lost the rest), and its data streams are whole (stream_problems;
    the recorder closes a session it was told completed as failed for them, saying them)."""
    streams = stream_problems(info, keys)
    problems = []
    if info.state != closed_as and not (streams and info.reason == describe(streams)):
        why = f": {info.reason}" if info.reason else ""
        problems.append(Problem("recording", f"the recording failed: session {info.name} "
                                f"was closed {info.state}{why}"))
    return problems + streams
