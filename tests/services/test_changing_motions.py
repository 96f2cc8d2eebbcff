"""Motions that change during a run, carried out in the virtual lab: each completes with
the target kept in view, its summary says what holds for a changing motion (largest
visual error, lost, acquired; no gain or phase), and one beyond the arm is refused with
its figure. Each run is under 10 s of lab time (the virtual lab runs ~2 lab-s per wall-s)."""

from __future__ import annotations

import pytest

from analysis.bounds import limit_deg
from protocol.codec import decode, encode
from protocol.config import ServiceConfig
from protocol.messages import MotionPlan
from services.run_result import report
from services.target_robot.core import MotionRefused
from services.virtual import VirtualLab

FOCAL_MM = 24.5


@pytest.fixture(scope="module")
def lab() -> VirtualLab:
    return VirtualLab(ServiceConfig())


@pytest.mark.parametrize("params, said", [
    ({"kind": "steps", "amplitudes_deg": "0.5,1.5", "period_s": "1", "cycles": "1"},
     "amplitude steps 0.5, 1.5 deg at a period of 1 s, 1 cycle each"),
    ({"kind": "chirp", "amplitude_deg": "1", "f0_hz": "0.3", "f1_hz": "1",
      "duration_s": "4"}, "chirp 1 deg from 0.3 to 1 Hz over 4.62 s"),
    ({"kind": "ramps", "velocities_dps": "4,8", "arc_deg": "10"},
     "ramps at 4, 8 deg/s, one 10 deg leg each"),
    ({"kind": "manoeuvre", "seed": "3", "duration_s": "5", "amplitude_deg": "1.5"},
     "manoeuvre (seed 3) within 1.5 deg over 5.00 s"),
])
def test_a_modest_changing_motion_is_tracked(lab: VirtualLab, params: dict[str, str],
                                             said: str) -> None:
    result = lab.run(params, focal_mm=FOCAL_MM, folder=None, name=params["kind"])
    assert result.outcome == "completed", result.reason
    s = result.summary
    assert s.kind == params["kind"] and s.acquired and not s.lost and s.lost_at_s is None
    assert s.gain is None and s.phase_deg is None and s.steady_errors_deg == ()
    # It moved the camera (a visual error at all), and within the field of view.
    assert 0.05 < s.max_visual_error_deg < limit_deg(FOCAL_MM, ServiceConfig().optics, 1.0)
    assert result.plan.motion_end_s - result.plan.motion_start_s >= 2.99  # 3-5 s of motion
    text = report(result)
    assert said in text and "no gain, phase or steady error" in text
    assert "target lost                      no" in text
    # The plan a session records reads back the same.
    assert decode(encode(result.plan), MotionPlan) == result.plan


def test_an_older_plan_reads_without_the_new_fields() -> None:
    old = (b'{"stamp_s":1.0,"seq":0,"kind":"ramp","radius_m":1.37,"duration_s":9.0,'
           b'"motion_start_s":2.0,"motion_end_s":7.0,"peak_velocity_dps":10.0,'
           b'"peak_acceleration_dps2":300.0,"velocity_dps":10.0,"arc_deg":20.0}')
    plan = decode(old, MotionPlan)
    assert plan.velocities_dps is None and plan.seed is None and plan.cruise_s == []


def test_a_changing_motion_beyond_the_arm_is_refused_with_its_figure(lab: VirtualLab) -> None:
    too_fast = {"kind": "chirp", "amplitude_deg": "3", "f0_hz": "0.5", "f1_hz": "4",
                "duration_s": "5"}
    with pytest.raises(MotionRefused, match=r"arc velocity of 74\.5 deg/s") as refused:
        lab.run(too_fast, focal_mm=FOCAL_MM, folder=None, name="too-fast")
    assert "lower the amplitude or the higher frequency" in str(refused.value)
