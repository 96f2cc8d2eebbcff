"""The head ignores readings that cannot be real (services/head/core.py), and says so."""

import math

import pytest

from protocol.messages import EncoderSample, VisionError
from services.head.core import HeadController, take_newest
from services.reporting import Throttle


def error(value_deg: float, focal_mm: float = 24.5) -> VisionError:
    return VisionError(stamp_s=0.0, seq=0, visual_error_deg=value_deg, score=0.95, lost=False,
                       exposure_s=0.0, processing_s=0.0005, field_seq=0, focal_mm=focal_mm,
                       u_px=300.0)


def encoder(pan_deg: float) -> EncoderSample:
    return EncoderSample(stamp_s=0.0, seq=0, pan_deg=pan_deg)


@pytest.mark.parametrize("forged, words", [
    (1e300, "stops"), (math.inf, "stops"), (math.nan, "stops"), (-91.0, "stops"),
    (45.0, "top speed"),  # 45 deg from the last reading 1.8 ms ago
])
def test_encoder_readings_that_cannot_be_real_are_ignored(forged: float, words: str) -> None:
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    throttle = Throttle()
    assert take_newest(head, [encoder(1.0)], [], 0.0, throttle) == []
    said = take_newest(head, [encoder(1.1), encoder(forged)], [], 0.0018, throttle)
    assert head.pan_deg == 1.1  # the newest plausible one is taken
    assert len(said) == 1 and said[0][0] == "ignored" and words in said[0][1]


def test_a_forged_reading_followed_by_a_real_one_in_the_same_cycle_is_still_said() -> None:
    """Before: only readings newer than the one taken were judged, so a forged encoder
    reading that a real one followed before the head's next cycle went unsaid."""
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    throttle = Throttle()
    take_newest(head, [encoder(1.0)], [], 0.0, throttle)
    said = take_newest(head, [encoder(1e300), encoder(1.1)], [error(25.0), error(0.5)],
                       0.0018, throttle)
    assert head.pan_deg == 1.1
    assert [words for _, words in said] == [
        "encoder reading 1e+300 deg ignored: beyond the pan axis's +-90 deg stops",
        "visual error 25 deg ignored: beyond half the field of view (7.44 deg at 24.5 mm)"]
    assert head.step(0.002).increment_deg == pytest.approx(0.1)  # the real 0.5 deg


def test_a_real_move_is_taken_even_after_a_long_gap() -> None:
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    throttle = Throttle()
    take_newest(head, [encoder(0.0)], [], 0.0, throttle)
    assert take_newest(head, [encoder(40.0)], [], 0.2, throttle) == []  # 200 deg/s
    assert head.pan_deg == 40.0


@pytest.mark.parametrize("forged, words", [
    (error(25.0), "half the field of view"),  # FOV/2 is 7.4 deg at 24.5 mm
    (error(8.0), "half the field of view"),
    (error(2.0, focal_mm=100.8), "half the field of view"),  # 1.8 deg at 100.8 mm
    (error(1.0, focal_mm=5.0), "lens"),
    (error(math.nan), "not a number"),
])
def test_visual_errors_the_camera_cannot_see_are_ignored(forged: VisionError, words: str
                                                         ) -> None:
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    said = take_newest(head, [], [error(0.5), forged], 0.0, Throttle())
    assert len(said) == 1 and words in said[0][1]
    assert head.step(0.001).increment_deg == pytest.approx(0.1)  # the real 0.5 deg


def test_the_largest_real_errors_pass() -> None:
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    assert take_newest(head, [], [error(7.3)], 0.0, Throttle()) == []
    assert take_newest(head, [], [error(-14.0, focal_mm=12.5)], 0.0, Throttle()) == []


def test_ignored_readings_are_said_a_few_times_a_second_then_counted() -> None:
    head = HeadController(K_C=0.2, hold_after_s=0.2)
    throttle = Throttle()
    said = []
    for i in range(1200):  # 2 s at 600 Hz
        said += take_newest(head, [], [error(25.0)], i / 600, throttle)
    assert 4 <= len(said) <= 8
    assert any("more visual error readings ignored" in detail for _, detail in said)
