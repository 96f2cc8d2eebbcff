"""The timing a session really had: durations counted where they happen (a loop's periods,
a hop's latencies) and read back over a run's motion.

Each service counts durations in 1 %-wide bins since it started (DurationCounter; on the
wire protocol.messages.Durations) and says them once a second in its status; what happened
in a motion is the difference of the first status after it began and the first after it
ended, as WorldTiming.between does for the world's counts. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import msgspec

from protocol.clock import ServiceClock
from protocol.messages import (
    ClockSetting,
    Durations,
    HeadStatus,
    HopTiming,
    SessionTiming,
    Spread,
    VisionStatus,
    WorldStatus,
)

STATUS_PERIOD_S = 1.0  # each service says its timing (world/status, head/status, ...) this often
BIN_RATIO = 1.01
FLOOR_S = 1e-6
_LOG_RATIO = math.log(BIN_RATIO)


def bin_of(value_s: float) -> int:
    """The bin holding `value_s`: 0 up to FLOOR_S, then i for (FLOOR_S r**(i-1), FLOOR_S r**i]."""
    if not value_s > FLOOR_S:  # also NaN
        return 0
    return max(1, math.ceil(math.log(value_s / FLOOR_S) / _LOG_RATIO - 1e-9))


def bin_value_s(index: int) -> float:
    """A bin's representative value (its geometric middle; 0 for bin 0): within 0.5 %."""
    return 0.0 if index <= 0 else FLOOR_S * BIN_RATIO ** (index - 0.5)


class DurationCounter:
    """Durations counted as they happen, by one thread; `snapshot` may be taken by another."""

    def __init__(self) -> None:
        self._counts: dict[int, int] = {}

    def add(self, value_s: float) -> None:
        index = bin_of(value_s)
        self._counts[index] = self._counts.get(index, 0) + 1

    def snapshot(self) -> Durations:
        # dict(d) of int keys runs in C under the GIL: a consistent copy while another
        # thread adds.
        return Durations(counts=dict(self._counts))


def clock_setting(clock: ServiceClock) -> ClockSetting:
    return ClockSetting(offset_s=clock.offset_s, drift_ppm=clock.drift_ppm)


def difference(first: Durations | None, last: Durations) -> dict[int, int]:
    """What was counted after `first` up to `last` (None: since the start)."""
    before = first.counts if first is not None else {}
    return {i: n - before.get(i, 0) for i, n in last.counts.items() if n > before.get(i, 0)}


def spread(counts: Mapping[int, int]) -> Spread | None:
    """The median, p99 and largest of counted durations (None: none counted)."""
    total = sum(counts.values())
    if total <= 0:
        return None
    bins = sorted(counts)

    def quantile_ms(q: float) -> float:
        reached = 0
        for index in bins:
            reached += counts[index]
            if reached >= q * total:
                return bin_value_s(index) * 1e3
        return bin_value_s(bins[-1]) * 1e3

    return Spread(count=total, p50_ms=quantile_ms(0.5), p99_ms=quantile_ms(0.99),
                  max_ms=bin_value_s(bins[-1]) * 1e3)


def hop(sender: str, receiver: str, sender_clock: ClockSetting, receiver_clock: ClockSetting,
        counts: Mapping[int, int]) -> HopTiming:
    """A hop's latency in the motion, only where the two clocks are configured alike."""
    comparable = sender_clock == receiver_clock
    clocks = f"{sender} clock -> {receiver} clock"
    if not comparable:
        clocks += (f" (offsets {sender_clock.offset_s:g} s / {receiver_clock.offset_s:g} s, "
                   f"drifts {sender_clock.drift_ppm:g} / {receiver_clock.drift_ppm:g} ppm: "
                   "not comparable)")
    return HopTiming(clocks=clocks, comparable=comparable,
                     latency=spread(counts) if comparable else None)


def world_window(first: WorldStatus, last: WorldStatus) -> tuple[float, int, int, int]:
    """What the world did between two of its status messages: its real-time factor, its
    slips, the fields it published and those it dropped."""
    wall_s = last.stamp_s - first.stamp_s
    return ((last.sim_time_s - first.sim_time_s) / wall_s if wall_s > 0 else 0.0,
            last.slips - first.slips, last.fields - first.fields,
            last.fields_dropped - first.fields_dropped)


def session_timing(engine: str, *,
                   head: tuple[HeadStatus, HeadStatus] | None,
                   vision: tuple[VisionStatus, VisionStatus] | None,
                   world: tuple[WorldStatus, WorldStatus] | None) -> SessionTiming:
    """The timing of a motion from each service's first status after it began and first
    after it ended (None: that service said nothing then)."""
    hops: dict[str, HopTiming] = {}
    timing = SessionTiming(engine=engine)
    if head is not None:
        h0, h1 = head
        timing = msgspec.structs.replace(
            timing, head_period=spread(difference(h0.period, h1.period)),
            head_missed=h1.missed - h0.missed)
    if world is not None:
        w0, w1 = world
        real_time_factor, slips, fields, dropped = world_window(w0, w1)
        timing = msgspec.structs.replace(
            timing, world_step_late=spread(difference(w0.step_late, w1.step_late)),
            world_slips=slips, real_time_factor=real_time_factor, fields=fields,
            fields_dropped=dropped,
            pan_saturated_s=(w1.pan_saturated_steps - w0.pan_saturated_steps)
            * (w1.sim_time_s / w1.steps if w1.steps else 0.0))
    if vision is not None:
        v0, v1 = vision
        timing = msgspec.structs.replace(
            timing, vision_fields=v1.fields - v0.fields, vision_skipped=v1.skipped - v0.skipped,
            vision_late=v1.late - v0.late)
    if world is not None and vision is not None:
        hops["world_to_vision"] = hop("world", "vision", world[1].clock, vision[1].clock,
                                      difference(vision[0].world_to_vision,
                                                 vision[1].world_to_vision))
    if vision is not None and head is not None:
        hops["vision_to_head"] = hop("vision", "head", vision[1].clock, head[1].clock,
                                     difference(head[0].vision_to_head,
                                                head[1].vision_to_head))
    if head is not None and world is not None:
        hops["head_to_world"] = hop("head", "world", head[1].clock, world[1].clock,
                                    difference(world[0].head_to_world,
                                               world[1].head_to_world))
    return msgspec.structs.replace(timing, hops=hops)


def describe_timing(timing: SessionTiming) -> str:
    """One line: the head's period and the hops' latencies, p50/p99."""
    parts = []
    if timing.head_period is not None:
        parts.append(f"head period p50 {timing.head_period.p50_ms:.3f} / p99 "
                     f"{timing.head_period.p99_ms:.3f} / max {timing.head_period.max_ms:.2f} "
                     f"ms, {timing.head_missed} missed")
    if timing.world_step_late is not None:
        parts.append(f"world steps late p99 {timing.world_step_late.p99_ms:.2f} ms")
    for name, h in timing.hops.items():
        label = name.replace("_to_", "->")
        parts.append(f"{label} " + (f"{h.latency.p50_ms:.2f}/{h.latency.p99_ms:.2f} ms"
                                    if h.latency is not None else
                                    "not comparable" if not h.comparable else "none"))
    return f"{timing.engine}: " + ("; ".join(parts) or "no service said its timing")
