"""The zoom controller (services/zoom_control/core.py): its estimate of the target motion,
its policy (out at once, in slowly), and whole virtual runs with it on: no loss, the zoom
changed, and the settled focal length the one `analysis/zoom` recommends."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import pytest

from analysis.bounds import ramp_error_deg, recommend_zoom, sinusoid_error_deg
from protocol.clock import ServiceClock
from protocol.codec import decode
from protocol.keys import Keys
from protocol.messages import FixationModel, HeadRecord, Optics, ZoomControlStatus
from services.bus import Reply
from services.params import QueryError
from services.virtual import VirtualLab
from services.zoom_control.core import (
    HOLD_IN_S,
    VIGILANT_FACTOR,
    VIGILANT_S,
    ZOOM_IN_LOG_PER_S,
    ZoomPolicy,
    envelope_trend,
    estimate_motion,
    goal_focal_mm,
    predicted_error_deg,
)
from tests.conftest import REPO

MODEL = FixationModel()
OPTICS = Optics()


def test_the_estimate_finds_amplitude_frequency_and_velocity() -> None:
    t = np.arange(0.0, 3.0, 1 / 60)
    target = 2.0 * np.sin(2 * math.pi * 0.8 * t + 0.3) + 5.0 * t - 1.0
    estimate = estimate_motion(t, target, seen_error_deg=0.5)
    assert estimate.amplitude_deg == pytest.approx(2.0, rel=0.03)
    assert estimate.freq_hz == pytest.approx(0.8, rel=0.04)
    assert estimate.velocity_dps == pytest.approx(5.0, rel=0.03)


def test_the_prediction_is_the_models_floored_by_what_was_seen_and_the_motor() -> None:
    t = np.arange(0.0, 3.0, 1 / 60)
    estimate = estimate_motion(t, 3.0 * np.sin(2 * math.pi * 1.0 * t), seen_error_deg=0.1)
    assert predicted_error_deg(MODEL, estimate) == pytest.approx(  # (+ a velocity of ~0)
        sinusoid_error_deg(MODEL, estimate.freq_hz, estimate.amplitude_deg), rel=1e-3)
    floored = estimate_motion(t, 0.1 * np.sin(2 * math.pi * 1.0 * t), seen_error_deg=1.5)
    assert predicted_error_deg(MODEL, floored) == 1.5
    # 3 deg at 2 Hz is beyond the motor's acceleration: the widest focal length.
    beyond = estimate_motion(t, 3.0 * np.sin(2 * math.pi * 2.0 * t), seen_error_deg=0.1)
    assert predicted_error_deg(MODEL, beyond) == math.inf
    assert goal_focal_mm(OPTICS, math.inf, 0.7) == OPTICS.focal_min_mm


def test_a_ramps_turn_is_not_taken_for_a_large_slow_sinusoid() -> None:
    # 8 deg/s out and back within the window (its steady error v T/K is 0.67 deg): a
    # sinusoid slower than the window holds, with an opposite ramp, fits it too, and
    # predicted 2 deg; the grid holds only periods the window does.
    t = np.arange(0.0, 3.0, 1 / 60)
    estimate = estimate_motion(t, 8.0 * np.minimum(t, 3.0 - t), seen_error_deg=0.7)
    assert estimate.freq_hz >= 1 / 3.0
    assert predicted_error_deg(MODEL, estimate) < 1.6 * ramp_error_deg(MODEL, 8.0)
    # A window the fit does not explain is predicted by the error it showed.
    jumps = estimate_motion(t, np.sign(np.sin(2 * math.pi * 0.7 * t)), seen_error_deg=0.7)
    assert jumps.explained < 0.98
    assert predicted_error_deg(MODEL, jumps) == 0.7


def test_out_at_once_in_slowly() -> None:
    policy = ZoomPolicy(OPTICS, 0.7)
    assert policy.next_focal_mm(30.0, 60.0, now_s=0.0, elapsed_s=0.1) == 30.0
    assert policy.next_focal_mm(100.0, 30.0, now_s=1.0, elapsed_s=0.1) is None  # held
    assert policy.next_focal_mm(100.0, 30.0, now_s=1.0 + HOLD_IN_S / 2, elapsed_s=0.1) is None
    step = policy.next_focal_mm(100.0, 30.0, now_s=1.0 + HOLD_IN_S, elapsed_s=0.1)
    assert step == pytest.approx(30.0 * math.exp(ZOOM_IN_LOG_PER_S * 0.1))
    assert policy.next_focal_mm(30.1, 30.0, now_s=3.0, elapsed_s=0.1) is None  # within 1 %


def test_after_a_change_the_margin_is_tighter_for_a_while() -> None:
    policy = ZoomPolicy(OPTICS, 0.7)
    assert policy.margin_at(10.0) == 0.7
    policy.changed(10.0)
    assert policy.margin_at(10.0 + VIGILANT_S / 2) == pytest.approx(0.7 * VIGILANT_FACTOR)
    assert policy.margin_at(10.0 + VIGILANT_S) == 0.7


def test_the_envelope_is_a_sinusoids_amplitude_and_its_trend_its_growth() -> None:
    t = np.arange(0.0, 3.0, 1 / 60)
    steady, slope = envelope_trend(t, 0.8 * np.sin(2 * math.pi * t), 1.0)
    assert steady == pytest.approx(0.8, rel=0.03) and abs(slope) < 0.05
    growing, slope = envelope_trend(t, (0.5 + 0.4 * t) * np.sin(2 * math.pi * t), 1.0)
    assert growing == pytest.approx(0.5 + 0.4 * t[-4], rel=0.05)
    assert slope == pytest.approx(0.4, rel=0.15)
    ramp, slope = envelope_trend(t, np.full_like(t, -0.6), None)  # no sinusoid: |e|
    assert ramp == pytest.approx(0.6) and slope == pytest.approx(0.0, abs=1e-9)


def test_the_envelope_is_not_taken_across_a_stall() -> None:
    """Errors held back by a stall (60 ms of fields), then arriving 4 ms apart, as the head's
    record dates them: the envelope is the amplitude still (taken across them it was 2.5 to
    3 times the amplitude, and its slope a growth of 1.3-1.8 deg/s)."""
    arrived = np.arange(0.0, 3.2, 1 / MODEL.field_rate_hz)
    error = 0.8 * np.sin(2 * math.pi * arrived + 0.4)
    held = (arrived > 2.80) & (arrived < 2.86)
    arrived[held] = 2.855 + 0.004 * np.arange(np.count_nonzero(held))
    assert np.all(np.diff(arrived) > 0)
    for newest_s in (2.90, 2.92, 2.95, 3.0, 3.05):
        taken = arrived <= newest_s
        envelope, slope = envelope_trend(arrived[taken], error[taken], 1.0)
        assert envelope == pytest.approx(0.8, rel=0.03) and abs(slope) < 0.1


def _auto_run(lab: VirtualLab, params: dict[str, str], margin: float = 0.7
              ) -> tuple[bool, list[ZoomControlStatus]]:
    statuses = lab._client.take(lab.keys.zoom_status, ZoomControlStatus)
    result = lab.run(params, focal_mm=24.5, folder=None, name="auto", zoom_margin=margin)
    assert not lab.zoom_loop.policy, "the plan stops the zoom controller at the motion's end"
    return result.summary.lost, [m.message for m in statuses.all()]


def test_a_constant_sinusoid_settles_where_analysis_zoom_says() -> None:
    lab = VirtualLab.started()
    lost, statuses = _auto_run(lab, {"kind": "sinusoid", "amplitude_deg": "4.0",
                                     "period_s": "2.0", "cycles": "6"})
    assert not lost
    assert lab.zoom_loop.zooms >= 2
    recommended = recommend_zoom(OPTICS, predicted_error_deg=sinusoid_error_deg(
        lab.config.model, 0.5, 4.0), margin=0.7).focal_mm
    settled = statuses[-1].focal_mm
    assert settled == pytest.approx(recommended, rel=0.10)


def test_an_amplitude_step_zooms_out_at_once_and_never_loses_the_target() -> None:
    lab = VirtualLab.started()
    lost, statuses = _auto_run(lab, {"kind": "steps", "amplitudes_deg": "0.5,3,0.5",
                                     "period_s": "1.0", "cycles": "4"})
    assert not lost
    focal = [s.focal_mm for s in statuses]
    drops = [later / max(focal[:i + 1]) for i, later in enumerate(focal)]
    assert min(drops) < 0.95, focal[::10]  # zoomed in for 0.5 deg, out for the 3 deg
    assert lab.zoom_loop.zooms >= 2


def test_a_ramp_turning_faster_at_the_longest_focal_length_is_a_change(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """At 125 mm a 5 deg/s ramp's error is a third of FOV/2, far inside the margin; turning
    back at 8 deg/s it about doubles at once. That is a change (the margin tightens), found
    against the prediction, not only when the error nears FOV/2; the leg before is not one."""
    lab = VirtualLab.started()
    changes: list[float] = []
    real_changed = ZoomPolicy.changed

    def changed(policy: ZoomPolicy, now_s: float) -> None:
        changes.append(now_s)
        real_changed(policy, now_s)

    monkeypatch.setattr(ZoomPolicy, "changed", changed)
    statuses = lab._client.take(lab.keys.zoom_status, ZoomControlStatus)
    result = lab.run({"kind": "ramps", "velocities_dps": "5,8", "arc_deg": "30"},
                     focal_mm=24.5, folder=None, name="auto", zoom_margin=0.7)
    assert not result.summary.lost
    assert max(m.message.focal_mm for m in statuses.all()) == OPTICS.focal_max_mm
    # The turn (the first leg's 30 deg at 5 deg/s, with the robot's accelerating to it), on
    # the controller's clock.
    clock = lab.clocks["zoom-controller"]
    turn_s = clock.reading_at(lab.motion_asked_s + result.plan.motion_start_s + 30.0 / 5.0)
    assert changes, "the faster turn was not taken for a change"
    assert min(changes) > turn_s - 0.5, (changes, turn_s)
    assert min(changes) < turn_s + 1.0, (changes, turn_s)


def test_plans_start_and_stop_the_zoom_controller() -> None:
    from services.plans import AutoZoom, AwaitMotionEnd, StartMotion, run_of, run_plan

    run = run_of({"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0"}, 24.5,
                 zoom_margin=0.6)
    steps = list(run_plan(run))
    start = steps.index(AutoZoom(0.6, 24.5))
    assert isinstance(steps[start - 1], StartMotion)  # (held until the motion proper)
    assert steps[steps.index(AwaitMotionEnd()) + 1] == AutoZoom(None)
    assert run.name.endswith("-autozoom") and run.experiment["zoom"] == "auto"


def test_bad_margins_get_clear_errors() -> None:
    lab = VirtualLab(VirtualLab.started().config)
    for margin in ("0", "1.5", "-0.2", "nan", "0x1"):
        with pytest.raises(QueryError) as refused:
            lab.network.query(lab.keys.zoom_auto, {"margin": margin})
        assert refused.value.parameter == "margin" and refused.value.allowed == "(0, 1]"
    with pytest.raises(QueryError) as refused:  # the lens's own range check
        lab.network.query(lab.keys.zoom_auto, {"margin": "0.7", "focal_mm": "500"})
    assert refused.value.parameter == "focal_mm" and "12.5" in refused.value.allowed
    with pytest.raises(QueryError, match="unknown"):
        lab.network.query(lab.keys.zoom_auto, {"speed": "1"})
    with pytest.raises(QueryError) as refused:
        lab.network.query(lab.keys.zoom_auto, {"margin": "0.7", "hold_s": "-1"})
    assert refused.value.parameter == "hold_s"
    reply = lab._client.ask(lab.keys.zoom_auto, {"off": "1"})
    assert decode(reply, ZoomControlStatus).active is False


def test_a_zoom_waits_for_the_head_unlocked_and_a_head_that_stops_answering_fails_the_run(
        ) -> None:
    """Issue 17: mid-run the head's answers to head/zoom stopped coming; the controller held
    its lock through each zoom's 2 s wait (zoom/auto queries timed out behind it), logged
    each zoom that timed out, said nothing of them on zoom/status, and the run ended
    "completed"."""
    lab = VirtualLab.started()
    statuses = lab._client.take(lab.keys.zoom_status, ZoomControlStatus)
    lock = threading.Lock()
    lab.zoom_loop._lock = lock  # (the live service's; the virtual lab needs none)
    zoom = lab.network.answers[lab.keys.head_zoom]
    free: list[bool] = []  # whether the controller's lock was free at each zoom

    def head_zoom(params: Mapping[str, str]) -> Reply:
        free.append(lock.acquire(blocking=False))
        if free[-1]:
            lock.release()
        if lab.zoom_loop.zooms == 1:  # the head stops answering after the controller's 2nd
            del lab.network.answers[lab.keys.head_zoom]
        return zoom(params)

    lab.network.answers[lab.keys.head_zoom] = head_zoom
    result = lab.run({"kind": "sinusoid", "amplitude_deg": "0.5", "period_s": "1.0",
                      "cycles": "4"}, focal_mm=24.5, folder=None, name="auto", zoom_margin=0.7)
    assert len(free) == 3 and all(free), free  # (the run's own zoom, and the controller's two)
    decided = [m.message for m in statuses.all()]
    assert lab.zoom_loop.zooms == 2 and decided[-1].failed > 1, decided[-1]
    assert decided[-1].failure is not None and "nobody answered" in decided[-1].failure
    assert result.outcome == "failed" and not result.summary.lost
    assert [p.kind for p in result.problems] == ["zoom"], result.problems
    assert "zooms were refused or not answered in time by the head (the last: the head did " \
           "not zoom to" in result.reason


def test_the_zoom_is_held_until_the_motion_proper_begins() -> None:
    """Started with hold_s (a run's move to its start point), the controller keeps the
    start's focal length that long, then zooms in on the target at rest."""
    lab = VirtualLab.started()
    lab.network.query(lab.keys.zoom_auto, {"margin": "0.7", "focal_mm": "24.5",
                                           "hold_s": "4.0"})
    lab.advance(3.9)
    assert lab.zoom_loop.zooms == 0 and lab.world.focal_mm == 24.5
    lab.advance(6.0)
    assert lab.zoom_loop.zooms > 0 and lab.world.focal_mm > 24.5


def test_the_shipped_plan_zooms_every_run_and_bad_zoom_keys_are_refused(tmp_path: Path
                                                                        ) -> None:
    from services.plans import PlanError, from_toml, plan_named

    runs = plan_named(str(REPO / "plans" / "zoom-auto.toml"))
    assert len(runs) == 8 and all(r.zoom_margin == 0.7 for r in runs)
    assert {r.kind for r in runs} == {"sinusoid", "ramp", "steps", "chirp", "ramps",
                                      "manoeuvre"}
    bad = tmp_path / "bad.toml"
    for line, words in (('zoom = "sometimes"', "zoom must be"),
                        ('zoom = "auto"\nzoom_margin = 1.5', "zoom_margin must be")):
        bad.write_text(f'[[run]]\nkind = "ramp"\nvelocity_dps = 5.0\n{line}\n')
        with pytest.raises(PlanError, match=words):
            from_toml(bad)


@pytest.mark.parametrize(("params", "focal_mm"), [
    ({"kind": "sinusoid", "amplitude_deg": "2.0", "period_s": "1.25", "cycles": "5"}, 24.5),
    pytest.param({"kind": "ramp", "velocity_dps": "6.0", "arc_deg": "30.0"}, 39.8,
                 marks=pytest.mark.slow),  # (10 s; the sinusoid's case is the default's)
])
def test_the_estimate_from_a_recorded_session(tmp_path: Path, params: dict[str, str],
                                             focal_mm: float) -> None:
    """The controller's estimator on a session the recorder wrote: the head's record, taken
    into the controller's own RecordWindow (the newest WINDOW_S of the motion), reconstructed
    the paper's way, gives the motion the robot made."""
    from services.sessions import recorded_prefix, session_streams
    from services.zoom_control.core import RecordWindow

    lab = VirtualLab.started()
    result = lab.run(params, focal_mm=focal_mm, folder=tmp_path, name="estimated")
    assert result.session is not None
    streams = session_streams(Path(result.session.path))
    plan = streams.plan
    if plan.kind == "ramp":  # the window inside the first stretch at constant velocity
        start_s, end_s = plan.cruise_s[0]
    else:
        start_s, end_s = plan.motion_start_s + 1.0, plan.motion_end_s
    start_s, end_s = streams.started_s + start_s, streams.started_s + end_s
    window = RecordWindow(MODEL.field_rate_hz)
    first_s = last_s = math.nan
    for m in streams.recorded.on(Keys(recorded_prefix(streams.recorded)).head_record):
        if start_s <= m.envelope.received_s <= end_s:
            window.add(decode(m.payload, HeadRecord))
            first_s = m.envelope.received_s if math.isnan(first_s) else first_s
            last_s = m.envelope.received_s
    view = window.view(MODEL)
    estimate = estimate_motion(view.target_t_s, view.target_deg, 0.0)
    # The world's ground truth over the same window, fitted alike.
    truth_received = np.array(streams.truth.received)
    truth_t = np.array(streams.truth.stamps)
    true_target, _ = streams.truth.columns()
    within = (truth_received >= max(first_s, last_s - window.span_s)) & (
        truth_received <= last_s)
    truth = estimate_motion(truth_t[within], true_target[within], 0.0)
    if plan.kind == "ramp":
        assert estimate.velocity_dps == pytest.approx(truth.velocity_dps, rel=0.03)
        assert abs(truth.velocity_dps) == pytest.approx(6.0, rel=0.05)
    else:
        # Within 2 %: the error is looked up in the whole record (thinned first, it was
        # taken up to a sample older than t + T_V, and the amplitude came out 3.5 % high at
        # 0.8 Hz, 8 % at 1.25 Hz).
        assert estimate.amplitude_deg == pytest.approx(truth.amplitude_deg, rel=0.02)
        assert estimate.freq_hz == pytest.approx(0.8, rel=0.03)
        assert abs(estimate.velocity_dps) < 0.1


def _record(target_deg: Callable[[np.ndarray], np.ndarray],
            pan_deg: Callable[[np.ndarray], np.ndarray], stall_s: tuple[float, float]
            ) -> list[HeadRecord]:
    """A 565 Hz head record of a tracked target: each field's error, K_V (target - pan) at
    its exposure's middle, arrives T_V after its exposure began; none arrives during
    `stall_s` (vision late: the record holds the last one, its age growing), and then those
    held back arrive at once."""
    field_s, record_s = 1.0 / MODEL.field_rate_hz, 1.0 / 565.0
    exposures = np.arange(0.0, 4.0, field_s)
    arrivals = exposures + MODEL.T_V_s
    arrivals[(arrivals > stall_s[0]) & (arrivals < stall_s[1])] = stall_s[1]
    middle = exposures + field_s / 2
    errors = MODEL.K_V * (target_deg(middle) - pan_deg(middle))
    stamps = np.arange(MODEL.T_V_s, 4.0, record_s)
    latest = np.searchsorted(arrivals, stamps, side="right") - 1  # (the error each holds)
    return [HeadRecord(stamp_s=float(t), seq=i, pan_deg=float(pan),
                       visual_error_deg=float(errors[k]),
                       visual_error_age_s=float(t - arrivals[k]),
                       increment_deg=0.0, tracking=True)
            for i, (t, pan, k) in enumerate(zip(stamps, pan_deg(stamps), latest, strict=True))]


def test_a_stale_error_is_neither_the_target_nor_growth() -> None:
    """A record holding an error vision did not replace in time (90 ms here) is left out:
    the target's amplitude and the error's envelope are those of the motion, where the held
    error and its catch-up (the pan moved on meanwhile) gave a target 0.3 deg off and an
    envelope past the threshold of a change."""
    from services.zoom_control.core import RecordWindow

    w = 2 * math.pi * 0.5

    def target(t: np.ndarray) -> np.ndarray:
        return 4.0 * np.sin(w * t)

    def pan(t: np.ndarray) -> np.ndarray:  # (the loop's response at 0.5 Hz, roughly)
        return 4.1 * np.sin(w * t - 0.35)

    error_amplitude_deg = abs(4.0 - 4.1 * np.exp(-0.35j))  # of target - pan
    window = RecordWindow(MODEL.field_rate_hz)
    stall = (3.7, 3.79)
    envelopes = []
    for record in _record(target, pan, stall):
        window.add(record)
        if stall[1] <= record.stamp_s <= stall[1] + 0.2 and record.seq % 5 == 0:
            view = window.view(MODEL)  # (the envelope as each decision after the stall saw it)
            envelopes.append(envelope_trend(view.error_t_s, view.error_deg, 0.5)[0])
    view = window.view(MODEL)
    held = (view.error_t_s > stall[0] + 1.5 / MODEL.field_rate_hz) & (view.error_t_s < stall[1])
    assert not held.any()  # (the stale records left out)
    estimate = estimate_motion(view.target_t_s, view.target_deg, 0.0)
    assert estimate.amplitude_deg == pytest.approx(4.0, rel=0.02)
    assert np.max(np.abs(view.target_deg - target(view.target_t_s))) < 0.1  # (held: 0.34)
    # Below a change's threshold at any margin (0.85 / 0.7 = 1.21 of the error at 0.7; with
    # the held error the envelope reached 1.63 of it 0.1 s after the stall).
    assert max(envelopes) < 1.15 * error_amplitude_deg
    assert min(envelopes) > 0.85 * error_amplitude_deg


def test_the_controller_stops_when_the_client_that_asked_for_it_is_gone() -> None:
    # A run with --zoom auto whose process is killed must not leave the controller zooming
    # the next run's lens: it holds the client's recorder/client token, and stops soon
    # after the token goes (not at once: a link that closes and comes back is no death).
    lab = VirtualLab.started()
    token = lab.keys.recorder_client("killed-run")
    with pytest.raises(QueryError, match="declare the liveliness token"):
        lab.network.query(lab.keys.zoom_auto, {"margin": "0.7", "client": "killed-run"})
    lab.network.endpoint(ServiceClock()).declare_liveliness(token)
    lab.network.query(lab.keys.zoom_auto, {"margin": "0.7", "client": "killed-run"})
    lab.advance(1.0)
    assert lab.zoom_loop.policy is not None
    lab.network.token_gone(token)
    lab.advance(1.0)
    assert lab.zoom_loop.policy is not None  # within the grace
    lab.advance(2.0)
    assert lab.zoom_loop.policy is None
    status = decode(lab._client.ask(lab.keys.zoom_auto, {"off": "1"}), ZoomControlStatus)
    assert status.active is False
