"""The virtual-time runner: its scheduler, its determinism, and the timing it models."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest

from analysis.identify import fit_plant_path
from protocol.codec import decode
from protocol.config import load_config
from protocol.messages import FixationModel, HeadRecord, VisionError
from services.recorder.store import read_session
from services.target_robot.core import MotionRefused, RobotCore
from services.virtual import VirtualLab, VirtualTiming
from services.virtual_bus import Scheduler
from sim.scene import PHYSICS_RATE_HZ, FixationScene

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
    return _records_of(lab, Path(run.session.path))


def _records_of(lab: VirtualLab, session: Path) -> tuple[list[HeadRecord], list[VisionError]]:
    recorded = read_session(session)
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


def test_the_plant_path_measured_from_the_head_record_is_the_modelled_one(tmp_path: Path
                                                                          ) -> None:
    """fit_plant_path, on a virtual run's head record alone, finds the world's motor and
    the delay VirtualTiming models (the two loops' phases drift, so one run's delay lies
    within a cycle of the mean)."""
    lab = VirtualLab.started(seed=3)
    params = {"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "0.6", "cycles": "8"}
    run = lab.run(params, focal_mm=24.5, folder=tmp_path, name="plant")
    assert run.session is not None
    records, _ = _records_of(lab, Path(run.session.path))
    t = np.array([r.stamp_s for r in records])
    increments = np.array([r.increment_deg for r in records])
    pan = np.array([r.pan_deg for r in records])
    fit = fit_plant_path("plant", t, increments, pan, guess=FixationModel())
    world = lab.config.world
    assert fit.T_A_s == pytest.approx(world.T_A_s, rel=0.05)
    assert fit.K_A == pytest.approx(world.K_A, rel=0.01)
    assert abs(fit.delay_s - VirtualTiming().plant_delay_s) < 1.0 / PHYSICS_RATE_HZ
    assert fit.residual_rms_deg < 0.02 * fit.signal_rms_deg
    with pytest.raises(ValueError, match="too short"):
        fit_plant_path("short", t[:300], increments[:300], pan[:300], guess=FixationModel())


def test_the_virtual_robot_plans_for_the_arm_the_world_enforces() -> None:
    """The world checks setpoints against world.arm_limit_scale times the lab's
    arm_limit_scale (here 0.25 x 2: an arm at half the Puma's rates); the robot plans for
    the same arm (as the live one plans for the world's), so it refuses up front a motion
    only the Puma can do. Before, it planned for the lab's 2x alone, and streamed what the
    world refused."""
    config = load_config(None)
    config = msgspec.structs.replace(config, world=msgspec.structs.replace(
        config.world, arm_limit_scale=0.25))
    lab = VirtualLab(config, arm_limit_scale=2.0)
    assert lab.robot.limit_scale == lab.world.arm_limit_scale == 0.5
    # The paper's fastest sinusoid: within the Puma's joint rates, beyond half of them.
    fastest = {"kind": "sinusoid", "amplitude_deg": "0.5", "period_s": "0.3"}
    scene = FixationScene()
    puma = RobotCore(lambda arc, radius, q0: scene.solve_arc(arc, radius, initial_q=q0))
    puma.start(fastest)
    with pytest.raises(MotionRefused, match="too much"):
        lab.robot.start(fastest)
