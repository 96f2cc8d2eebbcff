"""Vision's field check (services/vision/core.py read_field): any field it cannot use is
refused with the reason, never taken to the matcher."""

import pytest

from protocol.codec import encode
from protocol.messages import CameraField, Optics
from services.vision.core import BadField, read_field

OPTICS = Optics()


def meta(**changes: object) -> CameraField:
    fields: dict[str, object] = dict(stamp_s=10.0, seq=1, exposure_start_s=9.98,
                                     exposure_end_s=9.9967, width_px=640, height_px=480,
                                     focal_mm=24.5, renderer="projection", sub_steps=9,
                                     readout_s=0.001)
    fields.update(changes)
    return CameraField(**fields)  # type: ignore[arg-type]


def test_a_good_field_reads() -> None:
    field, image = read_field(bytes(640 * 480), encode(meta()), OPTICS)
    assert image.shape == (480, 640) and field.focal_mm == 24.5


@pytest.mark.parametrize("pixels, attachment, words", [
    (b"", encode(meta(width_px=0, height_px=0)), "0x0 field"),
    (bytes(320 * 240), encode(meta(width_px=320, height_px=240)), "the camera's is 640x480"),
    (bytes(640 * 479), encode(meta()), "bytes for a 640x480"),
    (bytes(640 * 480), encode(meta(focal_mm=5.0)), "outside the lens"),
    (bytes(640 * 480), encode(meta(exposure_end_s=1e300)), "times are absurd"),
    (bytes(640 * 480), b'{"stamp_s": 1, "seq"', "malformed CameraField"),
    (bytes(640 * 480), None, "without its CameraField"),
])
def test_bad_fields_are_refused_with_the_reason(pixels: bytes, attachment: bytes | None,
                                                words: str) -> None:
    with pytest.raises(BadField, match=words):
        read_field(pixels, attachment, OPTICS)
