"""The timing a session records (services/timing.py): durations in 1 % bins, their
percentiles over a window, a hop's latency only between clocks that relate, and the notes a
run gets where its timing left what the model assumes."""

import functools
import math

import numpy as np
import pytest

from protocol.clock import ServiceClock
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import (
    ClockSetting,
    Durations,
    HeadStatus,
    SessionTiming,
    VisionError,
    VisionStatus,
)
from services.head.core import HeadController, HeadLoop
from services.outcome import timing_notes, vision_run_problems
from services.timing import (
    BIN_RATIO,
    DurationCounter,
    bin_of,
    bin_value_s,
    difference,
    hop,
    session_timing,
    spread,
)
from services.virtual_bus import Scheduler, VirtualNetwork

SAME = ClockSetting()


def counted(values_s: list[float]) -> Durations:
    counter = DurationCounter()
    for v in values_s:
        counter.add(v)
    return counter.snapshot()


def test_a_bin_holds_its_values_within_half_a_percent() -> None:
    for value_s in (2e-6, 1.77e-3, 0.0123, 0.05, 3.0):
        index = bin_of(value_s)
        assert lower_edge_s(index) < value_s <= lower_edge_s(index + 1)
        assert bin_value_s(index) == pytest.approx(value_s, rel=0.005)
    # Nothing below a microsecond (nor a negative "latency", nor NaN) is lost: bin 0.
    assert {bin_of(v) for v in (0.0, 5e-7, -0.003, math.nan)} == {0}
    assert bin_value_s(0) == 0.0


def lower_edge_s(index: int) -> float:
    """The lower edge of bin `index` (> 0)."""
    return 1e-6 * BIN_RATIO ** (index - 1)


def test_percentiles_from_the_bins_match_the_values_within_a_percent() -> None:
    rng = np.random.default_rng(3)
    periods_s = list(1 / 565 + rng.gamma(2.0, 0.0001, 20_000))
    s = spread(counted(periods_s).counts)
    assert s is not None and s.count == 20_000
    assert s.p50_ms == pytest.approx(np.percentile(periods_s, 50) * 1e3, rel=0.01)
    assert s.p99_ms == pytest.approx(np.percentile(periods_s, 99) * 1e3, rel=0.01)
    assert s.max_ms == pytest.approx(max(periods_s) * 1e3, rel=0.01)
    assert spread({}) is None


def test_the_window_is_the_difference_of_two_cumulative_counts() -> None:
    before = [0.001] * 100
    during = [0.010] * 50 + [0.020]
    first, last = counted(before), counted(before + during)
    window = difference(first, last)
    assert sum(window.values()) == 51
    s = spread(window)
    assert s is not None
    assert s.p50_ms == pytest.approx(10.0, rel=0.005)
    assert s.max_ms == pytest.approx(20.0, rel=0.005)
    assert difference(None, first) == first.counts


def test_a_hop_between_clocks_configured_apart_is_not_comparable() -> None:
    counts = counted([0.002] * 10).counts
    same = hop("vision", "head", SAME, SAME, counts)
    assert same.comparable and same.latency is not None
    assert same.latency.p50_ms == pytest.approx(2.0, rel=0.005)
    assert same.clocks == "vision clock -> head clock"
    apart = hop("vision", "head", ClockSetting(offset_s=0.25), SAME, counts)
    assert not apart.comparable and apart.latency is None
    assert "not comparable" in apart.clocks and "0.25 s" in apart.clocks


def test_the_head_counts_a_visual_errors_age_when_its_cycle_takes_it() -> None:
    """Over the virtual network (0.3 ms a hop): errors stamped at 10 ms + k x 16.68 ms,
    head cycles every 1/565 s from 0.5 ms: each error's age is the first cycle at or after
    its arrival less its stamp."""
    scheduler = Scheduler()
    network = VirtualNetwork(scheduler, transport_s=0.0003)
    keys = Keys("fixlab")
    clock = ServiceClock(source=lambda: scheduler.now_s)
    vision = network.endpoint(clock)
    loop = HeadLoop(network.endpoint(clock), keys, HeadController.from_config(ServiceConfig()),
                    clock.now_s)
    period_s, field_s = 1 / 565, 1 / 59.94
    stamps_s = [0.010 + k * field_s for k in range(30)]

    def send(k: int) -> None:
        s = stamps_s[k]
        vision.publish(keys.vision_error, VisionError(
            stamp_s=s, seq=k, visual_error_deg=0.1, score=0.95, lost=False,
            exposure_s=s - 0.05, processing_s=0.001, field_seq=k, focal_mm=24.5, u_px=320.0))

    def cycle() -> None:
        loop.cycle(clock.now_s())

    for k, stamp_s in enumerate(stamps_s):
        scheduler.at(stamp_s, functools.partial(send, k))
    scheduler.every(period_s, 0.0005, cycle)
    scheduler.run_until(lambda: False, 0.6)
    cycles_s = 0.0005 + period_s * np.arange(int(0.6 / period_s) + 2)
    expected_s = [cycles_s[np.searchsorted(cycles_s, s + 0.0003 - 1e-12)] - s for s in stamps_s]
    s = spread(loop.vision_to_head.snapshot().counts)
    assert s is not None and s.count == len(stamps_s)
    assert s.p50_ms == pytest.approx(np.percentile(expected_s, 50) * 1e3, rel=0.01, abs=0.02)
    assert s.max_ms == pytest.approx(max(expected_s) * 1e3, rel=0.01)
    assert 0.3 <= s.p50_ms <= 0.3 + period_s * 1e3


def status(seq: int, periods_s: list[float], hops_s: list[float], missed: int,
           clock: ClockSetting = SAME) -> HeadStatus:
    return HeadStatus(stamp_s=float(seq), seq=seq, period=counted(periods_s), missed=missed,
                      cycles=len(periods_s), vision_to_head=counted(hops_s), clock=clock)


def test_a_runs_timing_and_the_notes_it_gets() -> None:
    first = status(1, [0.00177] * 565, [0.0015] * 60, missed=2)
    last = status(2, [0.00177] * 565 * 2 + [0.004] * 20, [0.0015] * 60 + [0.009] * 60,
                  missed=5)
    timing = session_timing("live", head=(first, last), vision=None, world=None)
    assert timing.head_missed == 3
    assert timing.head_period is not None
    assert timing.head_period.p50_ms == pytest.approx(1.77, rel=0.005)
    assert timing.head_period.p99_ms == pytest.approx(4.0, rel=0.005)
    assert timing.hops == {}  # no vision status: its clock is unknown, so no hop
    notes = timing_notes(timing)
    assert any("4.00 ms at p99" in n and "2.27 ms" in n for n in notes)
    assert any("missed 3 control cycles" in n for n in notes)
    slow = SessionTiming(engine="live", hops={"vision_to_head": hop(
        "vision", "head", SAME, SAME, difference(first.vision_to_head, last.vision_to_head))})
    latency = slow.hops["vision_to_head"].latency
    assert latency is not None and latency.count == 60
    assert latency.p50_ms == latency.p99_ms == pytest.approx(9.0, rel=0.005)
    assert timing_notes(slow) == ["vision to head took 9.0 ms at p99 (the model assumes at "
                                  "most 5 ms)"]
    assert timing_notes(SessionTiming(engine="live")) == []


def _vision_status(seq: int, fields: int, skipped: int, late: int) -> VisionStatus:
    return VisionStatus(stamp_s=float(seq), seq=seq, fields=fields,
                        world_to_vision=counted([0.001] * fields), clock=SAME,
                        skipped=skipped, late=late)


def test_fields_vision_skipped_in_the_motion_fail_the_run_beyond_the_dropped_bound() -> None:
    # 600 fields reached vision in the motion; it skipped 5 of them (under 2 %): the run
    # stands, with a note of its late visual errors. 30 skipped (its matcher behind) fail it.
    first = _vision_status(1, fields=100, skipped=1, late=0)
    fine = session_timing("live", head=None, vision=(first, _vision_status(
        2, fields=695, skipped=6, late=3)), world=None)
    assert (fine.vision_fields, fine.vision_skipped, fine.vision_late) == (595, 5, 3)
    assert vision_run_problems(fine) == []
    assert "vision published 3 visual errors late" in " ".join(timing_notes(fine))
    behind = session_timing("live", head=None, vision=(first, _vision_status(
        2, fields=670, skipped=31, late=0)), world=None)
    [problem] = vision_run_problems(behind)
    assert problem.kind == "timing"
    assert "vision skipped 30 of the 600 camera fields" in problem.text
    # A session recorded before vision said what it skipped judges nothing it cannot know.
    assert vision_run_problems(SessionTiming(engine="live")) == []
