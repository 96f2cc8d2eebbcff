import msgspec
import pytest

from analysis.bounds import ramp_error_deg, sinusoid_error_deg
from protocol.messages import FixationModel, MotionPlan, Optics
from services.analysis_service.core import AnalysisCore, QueryError

CORE = AnalysisCore(FixationModel(), Optics())


def test_bounds_sinusoid() -> None:
    reply = CORE.bounds({"focal_mm": "24.5", "freq_hz": "1"}, stamp_s=1.0, seq=7)
    assert (reply.stamp_s, reply.seq, reply.motion) == (1.0, 7, "sinusoid")
    assert reply.fov_deg == pytest.approx(14.883, abs=1e-3)
    assert reply.max_amplitude_deg is not None
    error = sinusoid_error_deg(CORE.model, 1.0, reply.max_amplitude_deg)
    assert error == pytest.approx(reply.fov_deg / 2)
    assert reply.model.source.startswith("paper defaults")


def test_bounds_ramp() -> None:
    reply = CORE.bounds({"focal_mm": "39.8", "velocity_dps": "10", "margin": "0.5"},
                        stamp_s=0.0, seq=0)
    assert reply.motion == "ramp" and reply.margin == 0.5
    assert reply.predicted_error_deg == pytest.approx(10 / 59.94 / 0.2)
    assert reply.max_velocity_dps == pytest.approx(reply.limit_deg * 0.2 * 59.94)
    assert reply.trackable is True


def test_zoom_sinusoid_and_ramp() -> None:
    sine = CORE.zoom({"amplitude_deg": "5", "freq_hz": "1"}, stamp_s=0.0, seq=0)
    assert sine.predicted_error_deg == pytest.approx(sinusoid_error_deg(CORE.model, 1.0, 5.0))
    assert sine.limit_deg == pytest.approx(sine.predicted_error_deg)
    assert 12.5 <= sine.focal_mm < 125 and not sine.lens_limited
    ramp = CORE.zoom({"velocity_dps": "10"}, stamp_s=0.0, seq=1)
    assert ramp.predicted_error_deg == pytest.approx(ramp_error_deg(CORE.model, 10.0))
    assert ramp.lens_limited and ramp.focal_mm == 125.0


def test_the_zoom_for_a_run_is_the_zoom_query_for_its_motion() -> None:
    """What a campaign report sets a constant motion's settled focal length against."""
    plan = MotionPlan(stamp_s=0.0, seq=0, kind="sinusoid", radius_m=1.34, duration_s=20.0,
                      motion_start_s=2.0, motion_end_s=18.0, peak_velocity_dps=10.0,
                      peak_acceleration_dps2=50.0)
    sine = msgspec.structs.replace(plan, amplitude_deg=2.0, period_s=0.8, cycles=6)
    ramp = msgspec.structs.replace(plan, kind="ramp", velocity_dps=8.0, arc_deg=40.0)
    chirp = msgspec.structs.replace(plan, kind="chirp", amplitude_deg=1.5, f0_hz=0.2,
                                    f1_hz=1.2)
    asked = CORE.zoom({"amplitude_deg": "2", "freq_hz": "1.25", "margin": "0.7"},
                      stamp_s=0.0, seq=0)
    assert CORE.zoom_for_run(sine, 0.7) == asked
    assert CORE.zoom_for_run(ramp, 0.7) == CORE.zoom(
        {"velocity_dps": "8", "margin": "0.7"}, stamp_s=0.0, seq=0)
    assert CORE.zoom_for_run(chirp, 0.7) is None  # (no one answer for a changing motion)
    with pytest.raises(QueryError, match="margin"):
        CORE.zoom_for_run(sine, 1.5)


def test_model_info() -> None:
    reply = CORE.model_info({}, stamp_s=0.0, seq=0)
    assert reply.critical_gain == pytest.approx(4 / 27, abs=1e-9)
    assert reply.stability_gain == pytest.approx(0.6180339887, abs=1e-9)


@pytest.mark.parametrize("params, parameter, words", [
    ({"freq_hz": "1"}, "focal_mm", "missing"),
    ({"focal_mm": "abc", "freq_hz": "1"}, "focal_mm", "not a number"),
    ({"focal_mm": "-24.5", "freq_hz": "1"}, "focal_mm", "[12.5, 125] mm"),
    ({"focal_mm": "nan", "freq_hz": "1"}, "focal_mm", "not a number"),
    ({"focal_mm": "inf", "freq_hz": "1"}, "focal_mm", "not a number"),
    ({"focal_mm": "200", "freq_hz": "1"}, "focal_mm", "lens"),
    ({"focal_mm": "24.5", "freq_hz": "0"}, "freq_hz", "(0, 29.97) Hz"),
    ({"focal_mm": "24.5", "freq_hz": "40"}, "freq_hz", "out of range"),
    ({"focal_mm": "24.5", "velocity_dps": "-3"}, "velocity_dps", "(0, 1000] deg/s"),
    ({"focal_mm": "24.5", "freq_hz": "1", "margin": "1.5"}, "margin", "(0, 1]"),
    ({"focal_mm": "24.5"}, "freq_hz", "exactly one"),
    ({"focal_mm": "24.5", "freq_hz": "1", "velocity_dps": "2"}, "velocity_dps", "exactly one"),
    ({"focal_mm": "24.5", "freq_hz": "1", "focal": "3"}, "focal", "unknown parameter"),
])
def test_bad_bounds_queries(params: dict[str, str], parameter: str, words: str) -> None:
    with pytest.raises(QueryError) as caught:
        CORE.bounds(params, stamp_s=0.0, seq=0)
    assert caught.value.parameter == parameter
    assert words in str(caught.value)


@pytest.mark.parametrize("params, words", [
    ({"freq_hz": "1"}, "missing parameter amplitude_deg"),
    ({"velocity_dps": "5", "amplitude_deg": "1"}, "amplitude_deg goes with freq_hz"),
    ({"amplitude_deg": "80", "freq_hz": "2"}, "no focal length in the lens range"),
    ({"velocity_dps": "0"}, "out of range"),
])
def test_bad_zoom_queries(params: dict[str, str], words: str) -> None:
    with pytest.raises(QueryError, match=words):
        CORE.zoom(params, stamp_s=0.0, seq=0)


def test_bounds_and_zoom_say_which_limit_binds() -> None:
    # At 24.5 mm the motor's acceleration binds before the field of view at 2 Hz; at
    # 100.8 mm the field of view is the tighter.
    wide = CORE.bounds({"focal_mm": "24.5", "freq_hz": "2"}, stamp_s=0.0, seq=0)
    assert wide.binding == "motor acceleration"
    assert wide.motor_max_amplitude_deg is not None and wide.max_amplitude_deg is not None
    assert wide.motor_max_amplitude_deg < wide.max_amplitude_deg
    narrow = CORE.bounds({"focal_mm": "100.8", "freq_hz": "2"}, stamp_s=0.0, seq=0)
    assert narrow.binding == "field of view"
    assert narrow.motor_max_amplitude_deg == wide.motor_max_amplitude_deg  # not optical
    ramp = CORE.bounds({"focal_mm": "19.9", "velocity_dps": "70"}, stamp_s=0.0, seq=0)
    assert ramp.binding == "motor velocity" and ramp.motor_max_velocity_dps == 60.0
    assert ramp.trackable is False  # within the field of view's 109 deg/s, not the motor's
    beyond = CORE.zoom({"amplitude_deg": "3", "freq_hz": "2"}, stamp_s=0.0, seq=0)
    assert beyond.binding == "motor" and beyond.motor_max_amplitude_deg is not None
    within = CORE.zoom({"amplitude_deg": "5", "freq_hz": "1"}, stamp_s=0.0, seq=0)
    assert within.binding == "field of view"
    assert CORE.bounds({"focal_mm": "24.5", "freq_hz": "1", "law": "predictive"},
                       stamp_s=0.0, seq=0).binding == ""
