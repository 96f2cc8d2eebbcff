"""`fixlab run`: one experiment against the running lab.

It checks the lab's services are alive, sets the zoom through the head controller, asks the
target robot for the motion, follows it (progress on stderr), and summarizes it from the
head's record and the world's ground truth. Each stream is stamped on its sender's clock;
the motion's window on each clock is found from when this client received the stream's
messages (the offset between that clock and this client's), never by assuming the clocks
agree.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import secrets
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from typing import Any, TypeVar

import zenoh

from analysis.predictive import Predictor
from protocol.codec import DecodeError, decode, encode
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import (
    FixationModel,
    HeadEvent,
    HeadRecord,
    HeadStatus,
    ModelReply,
    MotionPlan,
    MotionStatus,
    SessionInfo,
    SessionTiming,
    TruthSample,
    VisionError,
    VisionStatus,
    WorldStatus,
    ZoomControlStatus,
)
from services import plans
from services.bus import DRAIN_CAPACITY, ZENOH_TIMEOUT, drained, watch_router_links
from services.client import AliveWatcher, error_reply, error_text, query
from services.outcome import (
    DEFAULT_LIMITS,
    Problem,
    RunLimits,
    WorldTiming,
    commands_refused,
    followed_problems,
    recording_problems,
    world_ready_problems,
)
from services.plans import OpenSession, PlanStep, run_of, run_plan
from services.run_result import RunError as RunError
from services.run_result import RunResult as RunResult
from services.run_result import analyze_session as analyze_session
from services.run_result import head_law, run_law, summarize_streams
from services.run_result import report as report
from services.sessions import SessionError as SessionError
from services.sessions import SessionStreams as SessionStreams
from services.sessions import Stream
from services.sessions import recorded_config as recorded_config
from services.sessions import session_streams as session_streams
from services.timing import session_timing

LOOP_SERVICES = ("world", "target-robot", "vision", "head-controller")
# Tokens gone for this long before a run concludes anything: a link that closed and
# reconnected at once (the router closed it) shows every token gone for a moment.
GONE_GRACE_S = 1.0
StatusT = TypeVar("StatusT", WorldStatus, HeadStatus, VisionStatus)


class _Stream(Stream):
    """A stream received live, with this client's receive times (monotonic)."""

    def add(self, stamp: float, *values: Any) -> None:
        self.add_received(stamp, time.monotonic(), *values)


def status_window(received: Sequence[tuple[float, StatusT]], began_s: float, over_s: float
                  ) -> tuple[StatusT, StatusT] | None:
    """The statuses (received at monotonic times) whose counters bound a motion from
    `began_s` to `over_s`: the last received before it began (a stall straddling the start
    is counted: the status sent when the world resumes already holds its slip) and the
    first after it ended. None when there is no such pair (then the timing is unknown)."""
    before = [status for received_s, status in received if received_s <= began_s]
    after = [status for received_s, status in received if received_s >= over_s]
    if not after:
        return None
    if before:
        first = before[-1]
    else:  # no status before the motion: the first of them is the nearest bound there is
        first = next(status for received_s, status in received if received_s > began_s)
    last = after[0]
    if last.seq <= first.seq:
        return None
    return first, last


class _Collector:
    """What the run client hears of the lab while it runs. Each subscriber is drained on a
    thread of ours (services.bus.Drain): a run client held up (a loaded machine, a lock)
    never holds up its session's receiving thread, which made the router stall the lab and
    close this client's link. What it could not hear is a problem of the run (`problems`):
    an inbox that may have filled, or this client's own link to the router lost."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.truth = _Stream()
        self.record = _Stream()
        self.focal_seen: float | None = None  # the focal length of the newest visual error
        self.target_in_view: bool | None = None  # from the newest visual error
        self.status: list[MotionStatus] = []
        # The head's events and each visual error's focal length, with this client's receive
        # times (monotonic): the lens and the law the motion was seen under.
        self.head_events: list[tuple[float, HeadEvent]] = []
        self.fields_mm: list[tuple[float, float]] = []
        # The world's status messages with this client's receive times (monotonic).
        self.world_status: list[tuple[float, WorldStatus]] = []
        self.head_status: list[tuple[float, HeadStatus]] = []
        self.vision_status: list[tuple[float, VisionStatus]] = []
        self.zoom_status: list[tuple[float, ZoomControlStatus]] = []  # its decisions
        self.sessions_ended: dict[str, SessionInfo] = {}  # recorder/status, by session
        self.malformed = 0
        self.links_lost: list[str] = []  # when this client's link to a router closed (UTC)
        self.full: dict[str, int] = {}  # inboxes that may have filled, by key

        self._drains = [
            drained(session, key, consume, capacity=DRAIN_CAPACITY,
                    on_full=functools.partial(self._on_full, key))
            for key, consume in ((keys.world_truth, self._on_truth),
                                 (keys.head_record, self._on_record),
                                 (keys.vision_error, self._on_vision),
                                 (keys.target_status, self._on_status),
                                 (keys.head_events, self._on_head_event),
                                 (keys.world_status, self._on_world_status),
                                 (keys.head_status, self._on_head_status),
                                 (keys.vision_status, self._on_vision_status),
                                 (keys.recorder_status, self._on_recorder_status),
                                 (keys.zoom_status, self._on_zoom_status))]
        self._links = watch_router_links(session, self._on_link_lost)

    def _on_full(self, key: str, samples: int) -> None:
        with self.lock:
            self.full[key] = self.full.get(key, 0) + 1
        print(f"fixlab run: {samples} samples of {key} waited in a row to be taken (the "
              "inbox's capacity): this client was held up", file=sys.stderr)

    def _on_link_lost(self, at_utc: str) -> None:
        with self.lock:
            self.links_lost.append(at_utc)

    def problems(self) -> list[Problem]:
        """What this client could not hear of the run: its link to the router closed (what
        was sent meanwhile is lost), or an inbox that may have filled (the session's
        receiving thread waited: what it heard, it heard late)."""
        with self.lock:
            lost, full = list(self.links_lost), dict(self.full)
        found = []
        if lost:
            found.append(Problem("timing", f"this client lost its link to the router at "
                                 f"{', '.join(lost)} (the router went away, or closed the "
                                 "link because this process did not take what it sent): "
                                 "what the lab sent meanwhile is missing from the run"))
        if full:
            found.append(Problem("timing", "this client fell behind: its inbox of "
                                 f"{DRAIN_CAPACITY} samples filled on {', '.join(sorted(full))}"
                                 ", so it heard the lab late"))
        return found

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
                self.focal_seen = m.focal_mm
                self.target_in_view = not m.lost
                self.fields_mm.append((time.monotonic(), m.focal_mm))

    def _on_status(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, MotionStatus)
        if m is not None:
            with self.lock:
                self.status.append(m)

    def _on_head_event(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, HeadEvent)
        if m is not None:
            with self.lock:
                self.head_events.append((time.monotonic(), m))

    def _on_world_status(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, WorldStatus)
        if m is not None:
            with self.lock:
                self.world_status.append((time.monotonic(), m))

    def _on_head_status(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, HeadStatus)
        if m is not None:
            with self.lock:
                self.head_status.append((time.monotonic(), m))

    def _on_vision_status(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, VisionStatus)
        if m is not None:
            with self.lock:
                self.vision_status.append((time.monotonic(), m))

    def _on_zoom_status(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, ZoomControlStatus)
        if m is not None:
            with self.lock:
                self.zoom_status.append((time.monotonic(), m))

    def _on_recorder_status(self, sample: zenoh.Sample) -> None:
        m = self._decode(sample, SessionInfo)
        if m is not None and m.state != "recording":
            with self.lock:
                self.sessions_ended[m.name] = m

    def world_status_after(self, after_s: float, timeout_s: float) -> WorldStatus | None:
        """The first world status received after `after_s` (monotonic), waiting for it."""
        return self.status_after(self.world_status, after_s, timeout_s)

    def status_after(self, received: list[tuple[float, StatusT]], after_s: float,
                     timeout_s: float) -> StatusT | None:
        """The first of a service's statuses received after `after_s` (monotonic), waiting
        for it."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self.lock:
                for received_s, status in received:
                    if received_s >= after_s:
                        return status
            if time.monotonic() > deadline:
                return None
            time.sleep(0.05)

    def window(self, received: list[tuple[float, StatusT]], began_s: float, over_s: float,
               timeout_s: float) -> tuple[StatusT, StatusT] | None:
        """A service's statuses around a motion (status_window), waiting for the first
        after it ended."""
        if self.status_after(received, over_s, timeout_s) is None:
            return None
        with self.lock:
            return status_window(received, began_s, over_s)

    def close(self) -> None:
        self._links.undeclare()
        for drain in self._drains:
            drain.undeclare()


def _model(session: zenoh.Session, keys: Keys) -> tuple[FixationModel, str]:
    for answer in query(session, keys.analysis_model, timeout_s=1.0):
        if answer.ok is not None:
            return decode(answer.ok, ModelReply).model, "the analysis service's model"
    return ServiceConfig().model, "the paper's model (no analysis service answered)"


# How long a running recorder has to open a run's session.
START_RECORDING_S = 5.0


def _start_recording(session: zenoh.Session, keys: Keys, step: OpenSession, client: str
                     ) -> str:
    """Open a recorder session held by `client` (whose liveliness token the recorder
    watches: it closes the session if this process dies). Called when a recorder runs: one
    that does not answer refuses the run, which would otherwise go unrecorded in a lab that
    records."""
    experiment = json.dumps(step.experiment, separators=(',', ':'))
    answers = query(session, f"{keys.recorder_start}?name={step.name};frames={step.frames};"
                    f"client={client};experiment={experiment}", timeout_s=START_RECORDING_S)
    if not answers or answers[0].error == ZENOH_TIMEOUT:
        raise RunError(f"the recorder runs but did not answer {keys.recorder_start} within "
                       f"{START_RECORDING_S:g} s: the run would not be recorded", 2,
                       refused=True)
    if answers[0].ok is None:
        raise RunError(f"the recorder refused: {error_text(answers[0].error)}", 2,
                       refused=True)
    return decode(answers[0].ok, SessionInfo).name


def _stop_recording(session: zenoh.Session, keys: Keys, name: str, outcome: str, reason: str,
                    timing: SessionTiming | None = None) -> SessionInfo | str:
    """End the run's session, with the timing its motion had (the session's fixlab.timing
    record): its SessionInfo, or why the recorder could not end it."""
    selector = f"{keys.recorder_stop}?name={name};outcome={outcome}"
    if timing is not None:  # JSON of names and numbers: no ';' or '=' in it
        selector += ";timing=" + encode(timing).decode()
    if reason:
        selector += ";reason=" + reason.replace(";", ",").replace("=", ":")
    answers = query(session, selector, timeout_s=10.0)
    if not answers:
        return f"the recorder did not answer when asked to close session {name}"
    if answers[0].ok is None:
        return f"the recorder could not close session {name}: {error_text(answers[0].error)}"
    return decode(answers[0].ok, SessionInfo)


class RouterGone(RunError):
    """The router went away mid-run: nothing of the lab can be reached any more."""


def run_experiment(session: zenoh.Session, keys: Keys, params: dict[str, str], *,
                   focal_mm: float, progress: bool = True, record: bool = True,
                   frames: int = 0, limits: RunLimits = DEFAULT_LIMITS,
                   law: str | None = None, zoom_margin: float | None = None) -> RunResult:
    """Run one motion, recording it as a session when a recorder runs, and summarize it:
    its plan (services.plans.run_plan; the live lab waits for the target in view instead
    of settling), carried out over Zenoh, under `law` (None: the head's own), zoomed by the
    zoom controller with `zoom_margin` (None: at focal_mm throughout)."""
    plan = run_plan(run_of(params, focal_mm, law, zoom_margin), record=record, frames=frames,
                    settle_s=0.0)
    return carry_out(session, keys, plan, progress=progress, limits=limits)


def carry_out(session: zenoh.Session, keys: Keys, steps: Iterable[PlanStep], *,
              progress: bool = True, limits: RunLimits = DEFAULT_LIMITS,
              recording_required: bool = False) -> RunResult:
    """Interpret a run's plan against the running lab (services.plans.carry_out). RunError
    says why it could not start (exit 2) or failed (exit 1): a run that did not measure
    what it claims (the target never acquired, the world behind real time, the recording
    lost) fails, and its session is marked failed with the reason. With
    `recording_required` (a campaign's runs, measured from their sessions) a lab without a
    recorder refuses the run instead of running it unrecorded."""
    watcher = AliveWatcher(session, keys)
    collector = _Collector(session, keys)
    client = f"run-{os.getpid()}-{secrets.token_hex(4)}"
    client_token = session.liveliness().declare_token(keys.recorder_client(client))
    try:
        missing = watcher.wait_for(LOOP_SERVICES, 3.0)
        if missing:
            raise RunError(f"not running: {', '.join(sorted(missing))} (start the lab with "
                           "`fixlab up`)", 2)
        engine = LiveEngine(session, keys, watcher, collector, client, progress=progress,
                            limits=limits, recording_required=recording_required)
        result = plans.carry_out(steps, engine)
    finally:
        collector.close()
        watcher.close()
        client_token.undeclare()
    if result.outcome != "completed":
        failure = RunError(result.reason, 1, result, result.problems)
        failure.notes.extend(result.notes)
        raise failure
    return result


class LiveEngine:
    """The steps of a run's plan (services.plans.Engine) over Zenoh, in real time."""

    def __init__(self, session: zenoh.Session, keys: Keys, watcher: AliveWatcher,
                 collector: _Collector, client: str, *, progress: bool,
                 limits: RunLimits, recording_required: bool = False) -> None:
        self.session, self.keys, self.watcher, self.collector = session, keys, watcher, collector
        self.client, self.progress, self.limits = client, progress, limits
        self.recording_required = recording_required
        self.model, self.model_source = _model(session, keys)
        self.law: str | None = None  # the law the run asked the head for
        self.zooming = False  # the zoom controller zooms the run (its decisions are judged)
        self.recording: str | None = None
        self.started = 0.0
        self.timing: SessionTiming | None = None  # what the motion's timing was, once over

    def set_law(self, law: str) -> None:
        answers = query(self.session, f"{self.keys.head_law}?law={law}", timeout_s=2.0)
        if not answers or answers[0].ok is None:
            raise RunError(f"law refused: {error_text(answers[0].error if answers else None)}",
                           2, refused=True)
        self.law = law

    def set_zoom(self, focal_mm: float) -> None:
        _check_lab_ready(self.session, self.keys, self.collector, focal_mm, self.limits)

    def target_in_view(self, within_s: float) -> bool:
        deadline = time.monotonic() + within_s
        while not self.collector.target_in_view:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def pan_and_target(self) -> tuple[float, float] | None:
        with self.collector.lock:
            truth = self.collector.truth.values
            return (truth[-1][1], truth[-1][0]) if truth else None

    def settle(self, duration_s: float) -> None:
        time.sleep(duration_s)

    def auto_zoom(self, margin: float | None, focal_mm: float, hold_s: float = 0.0) -> None:
        selector = (f"{self.keys.zoom_auto}?off=1" if margin is None else
                    f"{self.keys.zoom_auto}?margin={margin!r};focal_mm={focal_mm!r};"
                    f"hold_s={hold_s:.6f};client={self.client}")
        answers = query(self.session, selector, timeout_s=5.0)
        if margin is None:
            self.zooming = False
            return  # (stopping: whatever it answers, the run's outcome stands)
        if not answers:
            raise RunError("no zoom controller answers zoom/auto: is it running "
                           "(`fixlab status`)?", 2, refused=True)
        if answers[0].ok is None:
            raise RunError(f"auto zoom refused: {error_text(answers[0].error)}", 2,
                           refused=True)
        self.zooming = True

    def open_session(self, step: OpenSession) -> None:
        if "recorder" in self.watcher.alive:
            self.recording = _start_recording(self.session, self.keys, step, self.client)
        elif self.recording_required:
            raise RunError("the recorder is not running, and this run is measured from its "
                           "session (start it: `fixlab up`)", 2, refused=True)
        else:
            print("fixlab run: the recorder is not running: this run is not recorded",
                  file=sys.stderr)

    def start_motion(self, params: dict[str, str]) -> MotionPlan:
        selector = self.keys.target_motion + "?" + ";".join(
            f"{k}={v}" for k, v in params.items())
        answers = query(self.session, selector, timeout_s=5.0)
        if not answers or answers[0].ok is None:
            refusal = error_reply(answers[0].error if answers else None)
            raise RunError(f"motion refused: {refusal.error}", 2, refused=True,
                           busy=refusal.kind == "busy")
        self.started = time.monotonic()
        return decode(answers[0].ok, MotionPlan)

    def follow(self, plan: MotionPlan, focal_mm: float) -> plans.Followed:
        collector, limits, started = self.collector, self.limits, self.started
        try:
            ended = _follow(plan, started, self.watcher, collector, self.session, self.keys,
                            self.progress)
        except RouterGone:
            self.recording = None  # nothing can be told: the recorder times it out
            raise
        over = time.monotonic()
        law = self._head_law()
        with collector.lock:
            result = summarize_streams(plan, started, collector.truth, collector.record,
                                       self.model, self.model_source, focal_mm, law=law)
        began = started + plan.motion_start_s
        world = collector.window(collector.world_status, began, over, limits.status_max_age_s)
        timing = WorldTiming.between(*world) if world is not None else None
        # Refusals count from the motion's request, as in virtual time: a setpoint refused
        # on the way to the start point leaves the motion proper starting elsewhere.
        asked = collector.window(collector.world_status, started, over, limits.status_max_age_s)
        if timing is not None and asked is not None:
            timing = dataclasses.replace(timing, refused=commands_refused(*asked))
        # The statuses come once a second: the last of them has come by now.
        had = session_timing(
            "live", world=world,
            head=collector.window(collector.head_status, began, over, limits.status_max_age_s),
            vision=collector.window(collector.vision_status, began, over,
                                     limits.status_max_age_s))
        self.timing = had
        with collector.lock:
            decisions, fields_mm = list(collector.zoom_status), list(collector.fields_mm)
            head_events = list(collector.head_events)
        observed = followed_problems(
            world=timing, timing=had, zoom_decisions=decisions if self.zooming else None,
            fields_mm=fields_mm, head_events=head_events, began_s=began, over_s=over,
            focal_mm=focal_mm, limits=limits) + collector.problems()
        if self.recording is not None:
            with collector.lock:
                early = collector.sessions_ended.get(self.recording)
            observed += recording_problems(self.recording, early,
                                           recorder_alive="recorder" in self.watcher.alive)
        return plans.Followed(dataclasses.replace(result, world=timing, timing=had), ended,
                              observed)

    def _head_law(self) -> tuple[str, Predictor | None]:
        """The law the run ran under and its parameters, from the head's config record
        (the P law's when the head does not answer)."""
        for answer in query(self.session, self.keys.config("head-controller"), timeout_s=1.0):
            if answer.ok is not None:
                return head_law(answer.ok, self.law)
        return run_law(self.law or "p", ServiceConfig().head)

    def close_session(self, outcome: str, reason: str) -> SessionInfo | str | None:
        name, self.recording = self.recording, None
        if name is None:
            return None
        with self.collector.lock:
            early = self.collector.sessions_ended.get(name)
        if early is not None:  # the recorder ended it first: how, it said then
            return early
        return _stop_recording(self.session, self.keys, name, outcome, reason, self.timing)


def _check_lab_ready(session: zenoh.Session, keys: Keys, collector: _Collector,
                     focal_mm: float, limits: RunLimits) -> None:
    """Before a run: the world holds real time, and the zoom is set."""
    # A world a moment behind (a burst of load) gets a few seconds to catch up.
    deadline = time.monotonic() + limits.catch_up_s
    since = time.monotonic() - limits.status_max_age_s
    while True:
        status = collector.world_status_after(since, limits.status_max_age_s)
        problems = world_ready_problems(status, limits)
        if not problems:
            break
        if status is None or time.monotonic() > deadline:
            raise RunError(f"refused: {problems[0]}", 2, problems=tuple(problems),
                           refused=True)
        since = time.monotonic()
    answers = query(session, f"{keys.head_zoom}?focal_mm={focal_mm!r}", timeout_s=2.0)
    if not answers or answers[0].ok is None:
        raise RunError(f"zoom refused: {error_text(answers[0].error if answers else None)}",
                       2, refused=True)
    deadline = time.monotonic() + 3.0
    while collector.focal_seen != focal_mm:  # wait until the fields have the new zoom
        if time.monotonic() > deadline:
            raise RunError(f"the vision server never reported a {focal_mm:g} mm field", 1)
        time.sleep(0.02)


def lab_gone(alive: set[str], *, router_token: bool) -> set[str] | None:
    """What of the lab a run needs is gone: {"router"} when the router is (a router of
    fixlab's own has a token; a zenohd has none, and then every token going at once is the
    router going), else the loop's services that are; None when all are there."""
    if "router" not in alive if router_token else not alive:
        return {"router"}
    return (set(LOOP_SERVICES) - alive) or None


def gone_failure(gone: set[str], links_lost: Sequence[str], into_s: float) -> RunError:
    """Why a run failed when `gone` stayed gone: this client's own link to the router, if it
    closed (`links_lost`, UTC), rather than the lab; else the router, or the services."""
    into = f"{into_s:.1f} s into the run"
    if links_lost:
        # (a router killed closes every link too: from here the two look the same)
        return RouterGone(f"run failed: this client lost its link to the router at "
                          f"{links_lost[-1]}, {into}, and did not get it back: the router "
                          "went away, or closed this client's link", 1)
    if gone == {"router"}:
        return RouterGone(f"run failed: the router went away {into} (every service became "
                          "unreachable)", 1)
    return RunError(f"run failed: {', '.join(sorted(gone))} stopped {into}", 1)


def _follow(plan: MotionPlan, started: float, watcher: AliveWatcher, collector: _Collector,
            session: zenoh.Session, keys: Keys, progress: bool) -> MotionStatus | None:
    """Follow the motion until the robot says it ended: its word (None when it is overdue);
    RunError when the lab fell apart meanwhile."""
    deadline = started + plan.duration_s + 10.0
    last_line = 0.0
    tty = progress and sys.stderr.isatty()
    router_token = "router" in watcher.alive
    missing_since: float | None = None  # since when a token the run needs has been gone
    try:
        while True:
            now = time.monotonic()
            with collector.lock:
                ended = [s for s in collector.status if s.state in ("finished", "aborted")]
            if ended:
                return ended[-1]
            gone = lab_gone(watcher.alive, router_token=router_token)
            if gone is None:
                missing_since = None
            else:
                missing_since = now if missing_since is None else missing_since
                if now - missing_since >= GONE_GRACE_S:
                    with collector.lock:
                        links_lost = list(collector.links_lost)
                    failure = gone_failure(gone, links_lost, now - started)
                    if not isinstance(failure, RouterGone):
                        query(session, keys.target_stop, timeout_s=1.0)
                    raise failure
                time.sleep(0.1)
                continue
            if now > deadline:
                return None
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


