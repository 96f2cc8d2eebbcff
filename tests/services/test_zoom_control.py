"""The zoom controller (services/zoom_control/core.py): its estimate of the target motion,
its policy (out at once, in slowly), and whole virtual runs with it on: no loss, the zoom
changed, and the settled focal length the one `analysis/zoom` recommends."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from analysis.bounds import ramp_error_deg, recommend_zoom, sinusoid_error_deg
from protocol.codec import decode
from protocol.messages import FixationModel, Optics, ZoomControlStatus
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
    as the controller takes it (tracking samples at about the field rate, a WINDOW_S
    window), reconstructed the paper's way, gives the motion the robot made."""
    from analysis.identify import reconstruct_target
    from services.sessions import session_streams
    from services.zoom_control.core import SAMPLE_EVERY_S, WINDOW_S

    lab = VirtualLab.started()
    result = lab.run(params, focal_mm=focal_mm, folder=tmp_path, name="estimated")
    assert result.session is not None
    streams = session_streams(Path(result.session.path))
    plan, record = streams.plan, streams.record
    stamps, received = np.array(record.stamps), np.array(record.received)
    pan, error, tracking = record.columns()
    if plan.kind == "ramp":  # the window inside the first stretch at constant velocity
        start_s, end_s = plan.cruise_s[0]
    else:
        start_s, end_s = plan.motion_start_s + 1.0, plan.motion_end_s
    start_s, end_s = streams.started_s + start_s, streams.started_s + end_s
    chosen = np.flatnonzero((received >= max(start_s, end_s - WINDOW_S)) & (received <= end_s)
                            & tracking.astype(bool))
    thinned = [chosen[0]]
    for i in chosen[1:]:
        if stamps[i] - stamps[thinned[-1]] >= SAMPLE_EVERY_S:
            thinned.append(i)
    t, target = reconstruct_target(stamps[thinned], pan[thinned], error[thinned],
                                   MODEL.T_V_s, MODEL.K_V)
    estimate = estimate_motion(t, target, 0.0)
    # The world's ground truth over the same window, fitted alike.
    truth_received = np.array(streams.truth.received)
    truth_t = np.array(streams.truth.stamps)
    true_target, _ = streams.truth.columns()
    within = (truth_received >= received[thinned[0]]) & (truth_received <= received[thinned[-1]])
    truth = estimate_motion(truth_t[within], true_target[within], 0.0)
    if plan.kind == "ramp":
        assert estimate.velocity_dps == pytest.approx(truth.velocity_dps, rel=0.03)
        assert abs(truth.velocity_dps) == pytest.approx(6.0, rel=0.05)
    else:
        # 3.5 % high here (2.074 against 2.003 deg): each error reaches the record a few ms
        # after T_V (transport, the head's cycle), which the paper's reconstruction does not
        # know, and at 0.8 Hz the error is 0.6 of the amplitude.
        assert estimate.amplitude_deg == pytest.approx(truth.amplitude_deg, rel=0.05)
        assert estimate.freq_hz == pytest.approx(0.8, rel=0.03)
        assert abs(estimate.velocity_dps) < 0.1
