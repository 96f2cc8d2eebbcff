import pytest

from protocol.messages import VisionError
from services.head.core import HeadController


def error(value_deg: float, *, lost: bool = False) -> VisionError:
    return VisionError(stamp_s=0.0, seq=0, visual_error_deg=value_deg, score=0.95, lost=lost,
                       exposure_s=0.0, processing_s=0.0005, field_seq=0, focal_mm=24.5,
                       u_px=300.0)


def test_proportional_law() -> None:
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    first = head.step(0.0)
    assert first.increment_deg == 0.0 and not first.tracking  # nothing seen yet
    head.on_visual_error(error(1.5), received_s=1.0)
    command = head.step(1.01)
    assert command.increment_deg == pytest.approx(0.3)
    assert command.tracking and command.event == ("tracking", "visual errors arriving")
    assert command.visual_error_age_s == pytest.approx(0.01)
    assert head.step(1.02).event is None  # said once


def test_holds_after_200_ms_without_a_visual_error() -> None:
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    head.on_visual_error(error(-1.0), received_s=0.0)
    assert head.step(0.19).increment_deg == pytest.approx(-0.2)
    late = head.step(0.21)
    assert late.increment_deg == 0.0 and not late.tracking
    assert late.event is not None and late.event[0] == "holding"
    assert "no visual error for 210 ms" in late.event[1]


def test_holds_when_the_target_is_lost() -> None:
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    head.on_visual_error(error(0.5), received_s=0.0)
    head.step(0.0)
    head.on_visual_error(error(0.0, lost=True), received_s=0.01)
    lost = head.step(0.02)
    assert lost.increment_deg == 0.0 and lost.event is not None
    assert "lost the target" in lost.event[1]
    head.on_visual_error(error(0.4), received_s=0.03)
    assert head.step(0.04).increment_deg == pytest.approx(0.08)


def test_a_head_that_lost_the_target_turns_home_and_tracks_again_when_it_is_found() -> None:
    """Lost for home_after_s, the head turns the pan back to 0 deg (where the target robot
    parks), bounded per cycle; a found target takes the law back at once."""
    head = HeadController(K_C=0.2, hold_after_s=0.05, home_after_s=1.0)
    head.on_encoder(18.4)
    dt_s = 1 / 565
    head.on_visual_error(error(0.0), received_s=-dt_s)  # tracking, on target
    t_s, pan_deg, events = 0.0, 18.4, []
    for _ in range(round(4.0 / dt_s)):  # then vision says lost, once a field
        if round(t_s / dt_s) % 9 == 1:
            head.on_visual_error(error(0.0, lost=True), received_s=t_s)
        command = head.step(t_s)
        if command.event is not None:
            events.append((t_s, command.event[0]))
        assert abs(command.increment_deg) <= 0.2
        assert command.increment_deg == 0.0 or t_s >= 1.0  # holds first, for home_after_s
        pan_deg += 55.0 * command.increment_deg * dt_s  # the motor: K_A x increment, deg/s
        head.on_encoder(pan_deg, t_s)
        t_s += dt_s
    assert [kind for _, kind in events] == ["tracking", "holding", "homing"]
    assert events[2][0] == pytest.approx(1.0, abs=0.01)
    assert abs(pan_deg) < 0.5  # home, near 0 deg
    head.on_visual_error(error(0.3), received_s=t_s)
    found = head.step(t_s + 0.001)
    assert found.tracking and found.event == ("tracking", "visual errors arriving")
    assert found.increment_deg == pytest.approx(0.06)  # the law's K_C x error, not homing


def test_a_head_whose_vision_fell_silent_does_not_turn_home() -> None:
    """Only a target reported lost sends the pan home: with no errors at all (vision
    gone), the head holds where it is."""
    head = HeadController(K_C=0.2, hold_after_s=0.05, home_after_s=1.0)
    head.on_encoder(10.0)
    head.on_visual_error(error(0.5), received_s=0.0)
    for t_s in (0.0, 0.1, 1.5, 3.0):
        assert head.step(t_s).increment_deg == (0.1 if t_s == 0.0 else 0.0)
