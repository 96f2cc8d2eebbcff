"""What the world publishes, from a world it steps (protocol.backend.SteppedBackend:
sim.world.SimWorld in this lab); shared
by the real-time world service and the virtual-time runner so both say the same thing."""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial

from protocol.backend import CommandRefused, Exposure, Field, SteppedBackend, StepResult
from protocol.codec import encode
from protocol.keys import Keys
from protocol.messages import (
    ArcSetpoint,
    CameraField,
    ClockSetting,
    Durations,
    EncoderSample,
    Message,
    PanCommand,
    TruthSample,
    WorldEvent,
    WorldStatus,
    ZoomCommand,
)
from services.bus import Bus, Sequences, messages
from services.reporting import Throttle, shorten
from services.timing import DurationCounter
from sim.render_cost import SapienCost

# Ground truth every 5th step (113 Hz): enough to validate against, and a fifth of the load
# it would put on the router, the recorder and every listener at 565 Hz.
TRUTH_EVERY = 5


def truth_sample(world: SteppedBackend, stamp_s: float, seq: int) -> TruthSample:
    target_deg, radius_m, pan_deg = world.truth()
    return TruthSample(stamp_s=stamp_s, seq=seq, target_deg=target_deg, pan_deg=pan_deg,
                       radius_m=radius_m)


def field_meta(world: SteppedBackend, frame: Field, stamp: Callable[[float], float], seq: int,
               readout_s: float) -> CameraField:
    """A field's metadata; `stamp` maps world time to the world's clock."""
    return CameraField(stamp_s=stamp(frame.exposure_end_s), seq=seq,
                       exposure_start_s=stamp(frame.exposure_start_s),
                       exposure_end_s=stamp(frame.exposure_end_s),
                       width_px=world.optics.width_px, height_px=world.optics.height_px,
                       focal_mm=frame.focal_mm, renderer=world.renderer.name,
                       sub_steps=frame.sub_steps, readout_s=readout_s)


class WorldLoop:
    """The world's service over a Bus, the same in both runners. Around each physics step
    the runner calls `take_commands` (what arrived since the last step, through the
    CommandIntake) and `publish_step` (the encoder, the truth every TRUTH_EVERY-th step,
    the world's events; it returns the exposure to render, if one ended); each rendered
    field goes out through `publish_field`. `stamp` maps world time to the world's clock,
    `now_s` is the world's clock; `said` hears every event as it is published."""

    def __init__(self, bus: Bus, keys: Keys, world: SteppedBackend, now_s: Callable[[], float], *,
                 said: Callable[[str, str], None] | None = None) -> None:
        self.bus, self.keys, self.world, self.now_s = bus, keys, world, now_s
        self.intake = CommandIntake(world)  # checks and rate-limits what the commands ask
        self._said = said
        self._seq = Sequences()
        self._pans = bus.take(keys.world_cmd_pan, PanCommand)
        self._zooms = bus.take(keys.world_cmd_zoom, ZoomCommand)
        self._arcs = bus.take(keys.world_cmd_arc, ArcSetpoint)
        self.steps = 0
        self.fields = 0
        self.pan_saturated_steps = 0  # steps a motor limit held the pan back (sim/motor.py)
        # Each pan command's age when a step takes it (services/timing.py; WorldStatus says it).
        self.head_to_world = DurationCounter()

    def take_commands(self, runner_s: float) -> None:
        """Apply what arrived since the last step (rates counted on the runner's clock)."""
        pans = self._pans.all()
        if pans:
            taken_s = self.now_s()
            for pan in pans:
                self.head_to_world.add(taken_s - pan.message.stamp_s)
        for kind, detail in self.intake.apply(zooms=messages(self._zooms.all()),
                                              arcs=messages(self._arcs.all()),
                                              pans=messages(pans), now_s=runner_s):
            self.event(kind, detail)

    def publish_step(self, result: StepResult, stamp: Callable[[float], float]
                     ) -> Exposure | None:
        keys, world = self.keys, self.world
        stamp_s = stamp(result.time_s)
        self.bus.publish(keys.world_encoder, EncoderSample(
            stamp_s=stamp_s, seq=self._seq.next(keys.world_encoder), pan_deg=result.pan_deg))
        if world.tick % TRUTH_EVERY == 0:
            self.bus.publish(keys.world_truth, truth_sample(
                world, stamp_s, self._seq.next(keys.world_truth)))
        for kind, detail in result.events:
            self.event(kind, detail)
        self.steps += 1
        self.pan_saturated_steps += result.pan_saturated
        return result.exposure

    def publish_field(self, frame: Field, stamp: Callable[[float], float]) -> None:
        """A rendered field, with its readout (from the exposure's end until now)."""
        readout_s = self.now_s() - stamp(frame.exposure_end_s)
        meta = field_meta(self.world, frame, stamp, self._seq.next(self.keys.world_field),
                          readout_s)
        self.bus.publish(self.keys.world_field, frame.image.tobytes(), encode(meta))
        self.fields += 1

    def event(self, kind: str, detail: str) -> None:
        if self._said is not None:
            self._said(kind, detail)
        self.bus.publish(self.keys.world_events, WorldEvent(
            stamp_s=self.now_s(), seq=self._seq.next(self.keys.world_events), kind=kind,
            detail=detail))


# The world takes one pan command and one arc setpoint per physics step (the head sends one
# pan command a step, the robot one setpoint every 2.3 steps), and one zoom per field (the
# lens moves toward its newest goal between fields, so more are never carried out; the lab's
# zoom controller asks the head for at most one every 0.1 s, a run's plan one at its start),
# each kind from one sender:
# - a second sender is a flood (FLOOD_REGRESSIONS sequence numbers that go back within
#   FLOOD_REGRESSION_S: one sender's stream arrives in order, a restarted one goes back
#   once): its kind is refused, and the pan held at rest (the lens where it is), until it
#   has stopped;
# - beyond that rate on average the excess is refused (the last valid command held): a
#   token bucket on the runner's clock refills at FLOOD_RATE_SHARE x the rate (a margin for
#   the senders' clocks) and holds FLOOD_BURST_S of it, so a stream bunched by a stalled
#   sender, router or world loop (stalls of 100-300 ms are seen on a loaded machine) is
#   taken, and a world behind real time does not refuse the head's own stream.
FLOOD_RATE_SHARE = 1.1
FLOOD_BURST_S = 0.5
ZOOM_RATE_HZ = 60.0  # one a field at the paper's 59.94 Hz
FLOOD_REGRESSIONS = 3
FLOOD_REGRESSION_S = 1.0
# Stamps are seconds on a service's clock; beyond this they are absurd (31,700 years).
MAX_STAMP_S = 1e12
MAX_SEQ = 2**53  # beyond this a sequence number no longer survives a JSON reader's float


class _RateGate:
    """Watches one kind of command as it arrives, and says when it is a flood: one a
    `per` (`rate_hz`) is what the world takes."""

    def __init__(self, rate_hz: float, per: str) -> None:
        self.per = f"one a {per} ({rate_hz:.0f} Hz)"
        self.rate_hz = FLOOD_RATE_SHARE * rate_hz
        self.burst = FLOOD_BURST_S * rate_hz
        self.tokens = self.burst
        self.flooded = False
        self.why = ""
        self._last_s: float | None = None
        self._last_seq: int | None = None
        self._regressions: deque[float] = deque()
        self.over_rate = False  # the bucket ran dry at the last offer

    def offer(self, commands: Sequence[Message], now_s: float) -> bool:
        """Count the commands arrived at `now_s`; True while the stream is a flood."""
        for command in commands:
            if self._last_seq is not None and command.seq <= self._last_seq:
                self._regressions.append(now_s)
            self._last_seq = command.seq
        while self._regressions and self._regressions[0] <= now_s - FLOOD_REGRESSION_S:
            self._regressions.popleft()
        if self._last_s is None:  # what queued before the world ran is no rate
            self._last_s = now_s
            return False
        elapsed_s = max(0.0, now_s - self._last_s)
        self._last_s = now_s
        # A world loop that stalled takes what queued meanwhile at once: the bucket holds
        # whatever the stall's time refills.
        cap = max(self.burst, elapsed_s * self.rate_hz)
        self.tokens = min(cap, self.tokens + elapsed_s * self.rate_hz) - len(commands)
        self.over_rate = self.tokens < 0
        self.tokens = max(0.0, self.tokens)
        self.flooded = len(self._regressions) >= FLOOD_REGRESSIONS
        return self.flooded


def check_fields(message: Message) -> None:
    """CommandRefused for a command whose stamp or sequence number cannot be real (JSON
    carries no NaN or infinity, so the numbers' own values are checked where they are used)."""
    if not (math.isfinite(message.stamp_s) and abs(message.stamp_s) <= MAX_STAMP_S):
        raise CommandRefused(f"stamp_s {shorten(message.stamp_s)} refused: need a clock "
                             f"reading within +-{MAX_STAMP_S:g} s")
    if not 0 <= message.seq < MAX_SEQ:
        raise CommandRefused(f"seq {shorten(message.seq)} refused: need 0 <= seq < 2^53")


class WorldTimeStamps:
    """The world clock's reading at a moment of world (simulation) time: an epoch, reset
    when the physics loop slips (world time resumes from now). A moment is stamped with the
    epoch it was simulated in: a field exposed before a slip and rendered after it keeps
    its own time (stamped with the new epoch it lay in the future, after its own readout)."""

    def __init__(self, epoch_s: float, elapsed: Callable[[float], float]) -> None:
        self._elapsed = elapsed  # the world clock's advance for an advance of world time
        self._epochs: deque[tuple[float, float]] = deque([(-math.inf, epoch_s)], maxlen=64)

    def resumed(self, world_time_s: float, epoch_s: float) -> None:
        """World time after `world_time_s` is stamped from `epoch_s` on."""
        self._epochs.append((world_time_s, epoch_s))

    def stamp(self, world_time_s: float) -> float:
        for since_s, epoch_s in reversed(self._epochs):
            if world_time_s > since_s:
                return epoch_s + self._elapsed(world_time_s)
        return self._epochs[0][1] + self._elapsed(world_time_s)  # older than kept: the oldest


class CommandIntake:
    """Takes the commands that arrived since the last physics step and applies what the
    world can carry out, before the next step; both runners call `apply` once per step and
    publish what it returns as WorldEvents.

    Each zoom is applied; of the setpoints and pan increments only the newest matters (the
    world holds it until the next), so only it is applied. A command is refused, and the
    last valid one held, when a field is absurd, when it is beyond the lens, the arm's joint
    rates (SimWorld.check_arc_rates) or the pan motor's speed, or when its kind comes faster
    than the world takes it or from a second sender: a flood of pan (zoom) commands holds
    the pan at rest (the lens where it is) while it lasts.
    Refusals are reported with a rate limit: the first few per second of each kind, then a
    count. `now_s` is the runner's clock (the monotonic clock live, the time line in the
    virtual runner): the rates are counted on it."""

    def __init__(self, world: SteppedBackend) -> None:
        self.world = world
        self.refused: Counter[str] = Counter()  # every refused command by kind, reported or not
        step_hz = 1 / world.dt_s
        self._gates = {"pan": _RateGate(step_hz, "physics step"),
                       "arc": _RateGate(step_hz, "physics step"),
                       "zoom": _RateGate(ZOOM_RATE_HZ, "field")}
        self._throttle = Throttle(first=3, interval_s=1.0)
        self._events: list[tuple[str, str]] = []
        self._now_s = 0.0
        self._arc_accepted_s = -math.inf  # when the last arc setpoint was taken

    def apply(self, *, zooms: Sequence[ZoomCommand], arcs: Sequence[ArcSetpoint],
              pans: Sequence[PanCommand], now_s: float) -> list[tuple[str, str]]:
        """Apply this step's commands; (kind, detail) events to report."""
        world = self.world
        self._now_s = now_s
        # (the flood gates count every step, so all are asked before any is used)
        zooms_gate, arcs_gate = self._gate("zoom", zooms), self._gate("arc", arcs)
        pans_gate = self._gate("pan", pans)
        if zooms_gate == "flood":
            world.set_zoom(world.focal_mm)  # the lens held where it is
        elif not zooms_gate:
            for zoom in zooms:
                self._attempt("zoom", zoom, partial(world.set_zoom, zoom.focal_mm))
        if arcs and not arcs_gate:
            arc = arcs[-1]

            def drive() -> None:
                goal = world.arc_goal(arc.arc_deg, arc.radius_m, arc.velocity_dps)
                world.check_arc_rates(goal, now_s - self._arc_accepted_s)
                world.drive_arc(goal)
                self._arc_accepted_s = now_s

            self._attempt("arc", arc, drive)
        if pans_gate == "flood":
            world.hold_pan()
        elif pans and not pans_gate:
            self._attempt("pan", pans[-1], partial(world.set_pan_command, pans[-1].increment_deg))
        for kind, held, span_s in self._throttle.summaries(now_s):
            self._events.append(("refused", f"{held} more {kind} refusals in the last "
                                            f"{span_s:.1f} s (not each reported)"))
        events, self._events = self._events, []
        return events

    def _gate(self, kind: str, commands: Sequence[Message]) -> str:
        """"" to take the newest of these commands; "excess" (refused: more than the world
        takes) or "flood" (refused: a second sender, the pan held at rest, the lens where
        it is)."""
        gate = self._gates[kind]
        was = gate.flooded
        if not gate.offer(commands, self._now_s):
            if was:
                self._events.append(("resumed", f"{kind} commands back to one sender"))
            if gate.over_rate and commands:  # refused, the last valid one held
                self.refused[kind] += len(commands)
                self._refusal(kind, f"{len(commands)} {kind} commands refused: more than "
                                    f"{gate.per} on average, beyond a {FLOOD_BURST_S:g} s "
                                    "burst")
                return "excess"
            return ""
        self.refused[kind] += len(commands)
        if not was:
            held = {"pan": " and holding the pan at rest",
                    "zoom": " and holding the lens where it is"}.get(kind, "")
            self._events.append(("refused", f"{kind} commands arriving from more than one "
                                            "sender (their sequence numbers interleave): "
                                            f"refusing them{held} while it lasts"))
        elif commands:
            self._refusal(kind, f"{len(commands)} {kind} commands refused: still a flood")
        return "flood"

    def _attempt(self, kind: str, message: Message, command: Callable[[], None]) -> None:
        try:
            check_fields(message)
            command()
        except CommandRefused as exc:
            self.refused[kind] += 1
            self._refusal(kind, str(exc))

    def _refusal(self, kind: str, detail: str) -> None:
        if self._throttle.admit(kind, self._now_s):
            self._events.append(("refused", detail))


# --- which renderer, and the world's health -------------------------------------------------

# A renderer runs live only if a field (every sub-step of its exposure) renders within this
# share of the field period at the 90th percentile: the render thread shares the CPU with
# the physics loop, Zenoh and the other services, and a field late by a period is dropped.
RENDER_BUDGET_SHARE = 0.6


class RendererRefused(ValueError):
    """The configured renderer cannot serve the live lab here."""


def percentile(values: Sequence[float], q: float) -> float:
    """The nearest-rank q-quantile (0 < q <= 1) of `values`; NaN when there are none."""
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


@dataclass(frozen=True, slots=True, kw_only=True)
class RendererChoice:
    """The renderer the live world uses, why, and what a field costs with it."""

    renderer: str
    reason: str
    render_ms_p50: float
    render_ms_p90: float
    budget_ms: float
    sapien_ms_p90: float | None = None  # SAPIEN's measured cost where it was measured

    def details(self) -> dict[str, object]:
        """For config/world (and so every session's metadata)."""
        return {"renderer": self.renderer, "renderer_reason": self.reason,
                "render_ms_p50": round(self.render_ms_p50, 3),
                "render_ms_p90": round(self.render_ms_p90, 3),
                "render_budget_ms": round(self.budget_ms, 3),
                "sapien_render_ms_p90": (None if self.sapien_ms_p90 is None
                                         else round(self.sapien_ms_p90, 3))}


def choose_renderer(asked: str, *, field_rate_hz: float, projection_s: Sequence[float],
                    sapien: SapienCost | None) -> RendererChoice:
    """The live world's renderer from measured costs (seconds per field, all sub-steps):
    SAPIEN's only where it keeps the field rate with margin. `asked` is world.renderer;
    an explicit "sapien" that cannot keep the rate is refused (RendererRefused): a world
    that drops fields makes every run on it wrong, and a virtual run gives SAPIEN's camera
    at any cost."""
    period_ms = 1000.0 / field_rate_hz
    budget_ms = RENDER_BUDGET_SHARE * period_ms
    budget = (f"the {budget_ms:.1f} ms budget ({RENDER_BUDGET_SHARE:g} of the "
              f"{period_ms:.2f} ms field period at {field_rate_hz:g} Hz)")
    ms = [v * 1000.0 for v in projection_s]

    def projection(reason: str, sapien_ms_p90: float | None = None) -> RendererChoice:
        return RendererChoice(renderer="projection", reason=reason,
                              render_ms_p50=percentile(ms, 0.5),
                              render_ms_p90=percentile(ms, 0.9), budget_ms=budget_ms,
                              sapien_ms_p90=sapien_ms_p90)

    if asked == "projection":
        return projection("configured (world.renderer = projection)")
    if asked not in ("auto", "sapien"):
        raise RendererRefused(f"world.renderer {asked!r}: auto, projection or sapien")
    if sapien is None or not sapien.device:
        why = "SAPIEN's renderer was not measured" if sapien is None else sapien.detail
        if asked == "sapien":
            raise RendererRefused(f"world.renderer = sapien, but {why}")
        return projection(f"no Vulkan device for SAPIEN's renderer here: {why}")
    sapien_ms = [v * 1000.0 for v in sapien.field_s]
    p90 = percentile(sapien_ms, 0.9) if sapien_ms else None
    if p90 is None:
        slow = (f"SAPIEN's renderer ({sapien.shader} shader) on {sapien.detail} drew no field "
                f"within {sapien.timed_out_s:g} s of start-up (its first render compiles its "
                f"shaders), far over {budget}")
    else:
        measured = (f"SAPIEN's renderer ({sapien.shader} shader) on {sapien.detail} takes p90 "
                    f"{p90:.1f} ms per field ({sapien.sub_steps} sub-steps, {len(sapien_ms)} "
                    "fields measured)")
        if p90 <= budget_ms:
            return RendererChoice(renderer="sapien", reason=f"{measured}, within {budget}",
                                  render_ms_p50=percentile(sapien_ms, 0.5), render_ms_p90=p90,
                                  budget_ms=budget_ms, sapien_ms_p90=p90)
        slow = f"{measured}, over {budget}"
    if asked == "sapien":
        raise RendererRefused(
            f"world.renderer = sapien cannot hold {field_rate_hz:g} Hz here: {slow}. Use "
            "world.renderer = auto or projection for the live lab (a virtual run renders "
            "SAPIEN's camera at any cost)")
    return projection(slow, sapien_ms_p90=p90)


class WorldHealth:
    """The world's timing as WorldStatus, one report per window. Pure: the runner passes
    the wall time and what its threads counted (cumulative counts, and the step lateness
    and field render times since the last report)."""

    def __init__(self, choice: RendererChoice, dt_s: float, started_wall_s: float) -> None:
        self.choice = choice
        self.dt_s = dt_s
        self._start_s = started_wall_s
        self._last_s, self._last_steps = started_wall_s, 0
        self._render_ms_p50 = choice.render_ms_p50
        self._step_late = DurationCounter()

    def report(self, *, wall_s: float, steps: int, slips: int, fields: int,
               fields_dropped: int, late_s: Sequence[float], render_s: Sequence[float],
               stamp_s: float, seq: int, head_to_world: Durations | None = None,
               clock: ClockSetting | None = None, pan_saturated_steps: int = 0,
               refused: Mapping[str, int] | None = None) -> WorldStatus:
        for late in late_s:
            self._step_late.add(late)
        window_s = wall_s - self._last_s
        window_steps = steps - self._last_steps
        self._last_s, self._last_steps = wall_s, steps
        if render_s:  # no field in the window: the last median stands (fields says why)
            self._render_ms_p50 = percentile(render_s, 0.5) * 1000.0
        since_s = wall_s - self._start_s
        return WorldStatus(
            stamp_s=stamp_s, seq=seq, renderer=self.choice.renderer,
            renderer_reason=self.choice.reason, render_ms_p50=self._render_ms_p50,
            real_time_factor=steps * self.dt_s / since_s if since_s > 0 else 0.0,
            window_real_time_factor=(window_steps * self.dt_s / window_s if window_s > 0
                                     else 0.0),
            window_s=window_s, sim_time_s=steps * self.dt_s, steps=steps, slips=slips,
            fields=fields,
            fields_dropped=fields_dropped, pan_saturated_steps=pan_saturated_steps,
            step_late_ms_p99=percentile(late_s, 0.99) * 1000.0 if late_s else 0.0,
            step_late=self._step_late.snapshot(), head_to_world=head_to_world or Durations(),
            clock=clock or ClockSetting(), refused=dict(refused or {}))
