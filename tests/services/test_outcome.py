"""The checks that decide whether a run measured what it claims (services/outcome.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from msgspec.structs import replace as msgspec_replace

from protocol.messages import HeadEvent, SessionInfo, WorldStatus, ZoomControlStatus
from services.experiment import status_window
from services.outcome import (
    WorldTiming,
    acquisition_problems,
    commands_refused,
    lens_and_law_problems,
    recording_problems,
    refusal_problems,
    world_ready_problems,
    world_run_problems,
    zoom_problems,
)

DT_S = 1 / 565


def status(stamp_s: float, *, steps: int, slips: int = 0, fields: int = 0, dropped: int = 0,
           window_rtf: float = 1.0, seq: int = 0) -> WorldStatus:
    return WorldStatus(stamp_s=stamp_s, seq=seq, renderer="projection", renderer_reason="test",
                       render_ms_p50=4.0, real_time_factor=1.0,
                       window_real_time_factor=window_rtf, window_s=1.0,
                       sim_time_s=steps * DT_S, steps=steps, slips=slips, fields=fields,
                       fields_dropped=dropped, step_late_ms_p99=0.5)


def test_a_world_at_real_time_passes() -> None:
    first = status(10.0, steps=5650, fields=600)
    last = status(20.0, steps=5650 + 5650, fields=1199, dropped=1)
    assert world_run_problems(WorldTiming.between(first, last)) == []
    assert world_ready_problems(last) == []


def test_the_issues_world_at_a_real_time_factor_of_0_122_fails() -> None:
    # The renderer-bound world of the issue: 370 fields (94 dropped), 487 slips.
    first = status(0.0, steps=0)
    last = status(30.0, steps=round(0.122 * 30 / DT_S), slips=487, fields=370, dropped=94)
    problems = [p.text for p in world_run_problems(WorldTiming.between(first, last))]
    assert any("behind real time: real-time factor 0.122" in p for p in problems)
    assert any("slipped 487 times" in p for p in problems)
    assert any("dropped 94 of 464 camera fields" in p for p in problems)
    ready = world_ready_problems(status(30.0, steps=1, window_rtf=0.122))
    assert ready and "behind real time" in ready[0].text and ready[0].kind == "timing"


def test_one_slip_or_three_percent_dropped_fails() -> None:
    first = status(0.0, steps=0)
    slipped = world_run_problems(WorldTiming.between(
        first, status(10.0, steps=5650, slips=1, fields=600)))
    assert "slipped 1 times" in slipped[0].text
    dropped = world_run_problems(WorldTiming.between(
        first, status(10.0, steps=5650, fields=582, dropped=18)))
    assert [p.text for p in dropped] == [
        "the world dropped 18 of 600 camera fields during the run (3.0 %, at most 2 % "
        "allowed)"]


def test_a_stall_straddling_the_motions_start_is_counted() -> None:
    # The world stopped from 0.3 s before the motion began (at 10.0) to 0.2 s after: the
    # status it sends on resuming, the first after the start, already holds the slip.
    received = [(9.5, status(9.5, steps=5367, seq=9)),
                (10.2, status(10.2, steps=5480, slips=1, seq=10)),
                (11.2, status(11.2, steps=6045, slips=1, seq=11)),
                (18.4, status(18.4, steps=10113, slips=1, seq=18))]
    window = status_window(received, 10.0, 18.0)
    assert window is not None and [s.seq for s in window] == [9, 18]
    texts = [p.text for p in world_run_problems(WorldTiming.between(*window))]
    assert any("slipped 1 times" in t for t in texts), texts
    assert any("real-time factor 0.944" in t for t in texts), texts
    # No status before the motion: the first after it is the nearest bound; none after
    # its end (or only the same one): the timing is unknown.
    assert [s.seq for s in status_window(received[1:], 10.0, 18.0) or ()] == [10, 18]
    assert status_window(received[:3], 10.0, 18.0) is None
    assert status_window(received[3:], 10.0, 18.0) is None


def test_no_status_means_unknown_timing() -> None:
    assert [p.text for p in world_run_problems(None)] == [
        "the world sent no status during the run: its timing is unknown"]
    assert "no status" in world_ready_problems(None)[0].text


def test_a_head_that_never_tracked_never_acquired_the_target() -> None:
    # The issue's run: "camera gain 0.000 ... target lost YES, 0.00 s ... (completed)".
    assert "never acquired" in acquisition_problems(False)[0].text
    assert acquisition_problems(True) == []


def test_a_recording_closed_by_someone_else_or_lost_fails() -> None:
    closed = SessionInfo(name="s1", path="/x/s1.mcap", experiment={}, started_at="",
                         state="completed", reason="")
    assert [p.text for p in recording_problems("s1", closed, recorder_alive=True)] == [
        "the recording ended before the run did: session s1 was closed completed"]
    full = SessionInfo(name="s1", path="/x/s1.mcap", experiment={}, started_at="",
                       state="failed", reason="disk full")
    assert "closed failed: disk full" in str(recording_problems("s1", full,
                                                                recorder_alive=True)[0])
    assert "recorder stopped" in str(recording_problems("s1", None, recorder_alive=False)[0])
    assert recording_problems("s1", None, recorder_alive=True) == []


def test_a_virtual_run_whose_camera_never_finds_the_target_fails(tmp_path: Path) -> None:
    # A vision server that finds nothing (no NCC peak reaches 0.999) stands for the issue's
    # untextured plate: the head never tracks, and the run must not say "completed".
    import msgspec

    from protocol.config import ServiceConfig
    from services.virtual import VirtualLab

    base = ServiceConfig()
    blind = msgspec.structs.replace(base, vision=msgspec.structs.replace(
        base.vision, score_threshold=0.999))
    from services.plans import RequireInView, RunStep, run_plan
    from services.target_robot.core import MotionRefused

    lab = VirtualLab(blind)
    lab.advance(1.0)
    sine = {"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0", "cycles": "2"}
    with pytest.raises(MotionRefused, match="the target is not in view"):
        lab.run(sine, focal_mm=24.5, folder=tmp_path, name="refused")
    # Carried out without the plan's in-view check, it runs, and the judgement fails it.
    unchecked = (step for step in run_plan(RunStep("blind", sine, 24.5))
                 if not isinstance(step, RequireInView))
    done = lab.carry_out(unchecked, folder=tmp_path)
    assert done.outcome == "failed"
    assert "never acquired" in done.reason
    assert done.session is not None and done.session.state == "failed"
    assert "never acquired" in done.session.reason


def _decided(stamp_s: float, *, failed: int = 0, active: bool = True) -> ZoomControlStatus:
    return ZoomControlStatus(stamp_s=stamp_s, seq=0, active=active, margin=0.7, focal_mm=40.0,
                             zooms=3, failed=failed,
                             failure="the head did not zoom to 40 mm: nobody answered "
                                     "fixlab/head/zoom within 0.5 s" if failed else None)


def test_a_zoom_controller_that_decided_all_along_passes() -> None:
    decisions = [(10.0 + 0.1 * i, _decided(0.1 * i)) for i in range(101)]
    assert zoom_problems(decisions, 10.0, 20.05) == []
    # Decisions the run heard 1.5 s late, in a bunch, were still made every 0.1 s.
    late = [(max(t, 15.0) if 13.5 < t < 15.0 else t, d) for t, d in decisions]
    assert zoom_problems(late, 10.0, 20.05) == []


def test_a_zoom_controller_that_stopped_deciding_or_whose_zooms_failed_fails() -> None:
    """Issue 17's run: 8.6 s into the motion the head stopped answering head/zoom and the
    controller's decisions stopped; the run ended "completed"."""
    decisions = [(10.0 + 0.1 * i, _decided(0.1 * i)) for i in range(87)]
    (problem,) = zoom_problems(decisions, 10.0, 25.0)
    assert problem.kind == "timing" and "decided nothing for 6.40 s from 8.6 s" in problem.text
    decisions.append((18.7, _decided(8.7, failed=2)))
    problems = zoom_problems(decisions, 10.0, 18.8)
    assert [p.kind for p in problems] == ["zoom"]
    assert [p.text for p in problems] == [
        "2 of the zoom controller's zooms were refused or not answered in time by the head "
        "(the last: the head did not zoom to 40 mm: nobody answered fixlab/head/zoom within "
        "0.5 s): the focal length was not known to be the one it decided"]
    (silent,) = zoom_problems([(5.0, _decided(0.0)), (11.0, _decided(1.0, active=False))],
                              10.0, 20.0)
    assert "decided nothing during the motion" in silent.text


def test_commands_the_world_refused_during_the_motion_fail_the_run() -> None:
    first = status(0.0, steps=0)
    refused = msgspec_replace(status(10.0, steps=5650, fields=600),
                              refused={"arc": 20, "pan": 3})
    assert commands_refused(first, refused) == {"arc": 20, "pan": 3}
    texts = [p.text for p in world_run_problems(WorldTiming.between(first, refused))]
    assert texts == [
        "the world refused 20 of the target robot's arc setpoints: the target did not move "
        "as planned (world/events says why)",
        "the world refused 3 of the head's pan commands: the pan did not do what the loop "
        "asked (world/events says why)"]
    # Refusals before the run (counted since the world started) are not the run's.
    assert commands_refused(refused, refused) == {}
    assert refusal_problems({}) == []


def test_a_virtual_run_whose_world_refuses_the_robots_setpoints_fails(tmp_path: Path) -> None:
    # A world whose arm turns slower than the robot plans for (two hosts configured apart):
    # the robot's motion passes its own check, the world refuses its setpoints mid-motion,
    # and the run must not say "completed".
    from protocol.config import ServiceConfig
    from services.virtual import VirtualLab

    lab = VirtualLab(ServiceConfig())
    world = lab.world_loop.world
    world._speed_rad_s = world._speed_rad_s * 0.2  # type: ignore[attr-defined]
    lab.advance(1.0)
    done = lab.run({"kind": "sinusoid", "amplitude_deg": "5.0", "period_s": "1.0",
                    "cycles": "2"}, focal_mm=24.5, folder=tmp_path, name="refused")
    assert done.outcome == "failed"
    assert "refused" in done.reason and "arc setpoints" in done.reason
    assert done.session is not None and done.session.state == "failed"


def test_a_run_whose_own_link_closed_says_so_rather_than_that_the_lab_went() -> None:
    from services.experiment import LOOP_SERVICES, RouterGone, gone_failure, lab_gone

    everyone = {"router", *LOOP_SERVICES}
    assert lab_gone(everyone, router_token=True) is None
    assert lab_gone(set(), router_token=True) == {"router"}
    assert lab_gone(set(LOOP_SERVICES), router_token=False) is None  # (a zenohd: no token)
    assert lab_gone(set(), router_token=False) == {"router"}
    assert lab_gone(everyone - {"vision"}, router_token=True) == {"vision"}
    # The router closed this client's link: every token seemed to go at once.
    own = gone_failure({"router"}, ["02:03:04.005Z"], 3.24)
    assert isinstance(own, RouterGone)
    assert str(own).startswith("run failed: this client lost its link to the router at "
                               "02:03:04.005Z, 3.2 s into the run")
    router = gone_failure({"router"}, [], 3.24)
    assert isinstance(router, RouterGone) and "the router went away 3.2 s" in str(router)
    world = gone_failure({"world"}, [], 3.24)
    assert not isinstance(world, RouterGone)
    assert str(world) == "run failed: world stopped 3.2 s into the run"


def _law_event(detail: str) -> HeadEvent:
    return HeadEvent(stamp_s=0.0, seq=0, kind="law", detail=detail)


def test_fields_at_another_focal_length_or_a_law_changed_in_the_motion_fail() -> None:
    fields = [(t / 60, 60.6) for t in range(600)]  # ten seconds of fields at 60.6 mm
    assert lens_and_law_problems(fields, [], 1.0, 9.0, 60.6, zoomed=False) == []
    zoomed_in = [*fields[:300], *((t / 60, 80.5) for t in range(300, 600))]
    [problem] = lens_and_law_problems(zoomed_in, [], 1.0, 9.0, 60.6, zoomed=False)
    assert problem.kind == "zoom" and "241 of the motion's camera fields" in problem.text
    assert "80.5 mm" in problem.text
    # A run zoomed by its own zoom controller changes focal length, as it claims.
    assert lens_and_law_problems(zoomed_in, [], 1.0, 9.0, 60.6, zoomed=True) == []
    # Outside the motion (set-up, the tail) the lens and the law are the run's business.
    assert lens_and_law_problems(zoomed_in, [], 1.0, 4.9, 60.6, zoomed=False) == []
    before = [(0.5, _law_event("control law set to predictive"))]
    assert lens_and_law_problems(fields, before, 1.0, 9.0, 60.6, zoomed=False) == []
    during = [(5.0, _law_event("control law set to predictive"))]
    [problem] = lens_and_law_problems(fields, during, 1.0, 9.0, 60.6, zoomed=True)
    assert problem.kind == "law" and "control law set to predictive" in problem.text


def test_a_virtual_run_zoomed_by_another_clients_controller_fails() -> None:
    # A zoom controller another client left running (its client died) zooms the lens
    # through a fixed-zoom run: the run must not say it measured at 60.6 mm.
    from services.plans import ramp, run_plan
    from services.virtual import VirtualLab

    lab = VirtualLab.started()
    lab.network.query(lab.keys.zoom_auto, {"margin": "0.7", "focal_mm": "24.5",
                                           "hold_s": "0"})
    done = lab.carry_out(run_plan(ramp(4.0, 60.6)), folder=None)
    assert done.outcome == "failed"
    assert "came at another focal length than the run's 60.6 mm" in done.reason


def test_a_virtual_run_whose_law_is_changed_mid_motion_fails(tmp_path: Path) -> None:
    from services.virtual import VirtualLab

    lab = VirtualLab.started()
    # Another client switches the head's law two seconds into the motion.
    def switch_law() -> None:
        lab.network.query(lab.keys.head_law, {"law": "predictive"})

    lab.scheduler.at(lab.scheduler.now_s + 3.0, switch_law)
    done = lab.run({"kind": "sinusoid", "amplitude_deg": "5.0", "period_s": "2.0",
                    "cycles": "2"}, focal_mm=24.5, folder=tmp_path, name="law-changed")
    assert done.outcome == "failed"
    assert "control law changed during the motion (control law set to predictive)" in done.reason
    assert done.session is not None and done.session.state == "failed"
