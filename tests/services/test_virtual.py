"""The virtual-time runner: its scheduler, its determinism, and the timing it models."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocol.codec import decode
from protocol.messages import HeadRecord, VisionError
from services.recorder.store import read_session
from services.virtual import Scheduler, VirtualLab, VirtualTiming

SHORT = {"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0", "cycles": "2"}


def test_the_scheduler_runs_events_in_time_order_and_ties_in_order_given() -> None:
    scheduler = Scheduler()
    seen: list[str] = []
    scheduler.at(0.2, lambda: seen.append("b"))
    scheduler.at(0.1, lambda: seen.append("a"))
    scheduler.at(0.2, lambda: seen.append("c"))
    scheduler.every(0.25, 0.05, lambda: seen.append("tick"))
    assert not scheduler.run_until(lambda: False, 0.6)
    assert seen == ["tick", "a", "b", "c", "tick", "tick"]
    assert scheduler.now_s == 0.6


def _record(tmp_path: Path, seed: int, name: str) -> tuple[list[HeadRecord], list[VisionError]]:
    lab = VirtualLab.started(seed=seed)
    run = lab.run(SHORT, focal_mm=24.5, folder=tmp_path / name, name=name)
    assert run.outcome == "completed" and run.session is not None and not run.lost
    recorded = read_session(Path(run.session.path))
    records = [decode(m.payload, HeadRecord) for m in recorded.on(lab.keys.head_record)]
    errors = [decode(m.payload, VisionError) for m in recorded.on(lab.keys.vision_error)]
    return records, errors


def test_the_same_seed_gives_the_same_run_and_another_seed_another(tmp_path: Path) -> None:
    first = _record(tmp_path, 7, "a")
    again = _record(tmp_path, 7, "b")
    other = _record(tmp_path, 8, "c")
    assert len(first[0]) > 2000 and len(first[1]) > 200
    assert first == again  # every head record and visual error, to the bit
    assert first[1] != other[1]  # the sensor noise differs, so the matches do


def test_the_modelled_plant_delay_is_the_two_latencies() -> None:
    timing = VirtualTiming()
    assert timing.plant_delay_s == pytest.approx(2 * (timing.transport_s + timing.scheduling_s))
    with pytest.raises(ValueError, match="between two"):
        VirtualTiming(head_phase_s=0.0)
