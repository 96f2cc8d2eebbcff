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
