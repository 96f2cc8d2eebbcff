"""What `fixlab view` computes: thinning, the shrunk field and its overlay, the target
reconstructed from the head record, the head loop's period, and the events of its own page."""

from __future__ import annotations

import base64
import json
import math

import numpy as np
import pytest

from analysis.optics import fov_deg
from protocol.messages import CameraField, HeadRecord, Optics, VisionError
from services.view_core import (
    STATUS_OVERLAY,
    STATUS_SHOWN,
    Frame,
    HeadHistory,
    PageFeed,
    Throttle,
    ViewRates,
    exposure_end_epoch_s,
    field_overlay,
    shrink,
    status_parts,
    template_px,
)

OPTICS = Optics()


def _meta(seq: int = 0, focal_mm: float = 24.5) -> CameraField:
    return CameraField(stamp_s=1.0, seq=seq, exposure_start_s=0.98, exposure_end_s=0.9967,
                       width_px=OPTICS.width_px, height_px=OPTICS.height_px,
                       focal_mm=focal_mm, renderer="projection", sub_steps=9, readout_s=0.004)


def _match(u_px: float, lost: bool = False) -> VisionError:
    return VisionError(stamp_s=1.05, seq=0, visual_error_deg=0.5, score=0.9, lost=lost,
                       exposure_s=0.98, processing_s=0.001, field_seq=0, focal_mm=24.5,
                       u_px=u_px)


def test_the_throttle_lets_through_at_most_its_rate_by_the_samples_time() -> None:
    gate = Throttle(10.0)
    times = np.arange(0, 1.0, 1 / 59.94)  # one second of fields
    passed = [t for t in times if gate.due(float(t))]
    assert len(passed) == 10
    assert np.all(np.diff(passed) >= 0.1 - 1e-9)
    assert gate.due(-5.0)  # a clock that went back (a replay again): start over


def test_a_field_is_shrunk_by_taking_every_nth_pixel() -> None:
    pixels = np.arange(480 * 640, dtype=np.uint32).astype(np.uint8).reshape(480, 640)
    small = shrink(pixels.tobytes(), 640, 480, 2)
    assert small.shape == (240, 320) and np.array_equal(small, pixels[::2, ::2])
    with pytest.raises(ValueError, match="bytes"):
        shrink(b"\x00" * 10, 640, 480, 2)
    assert ViewRates().describe(59.94, 640, 480).startswith(
        "fields shown: at most 1 of 59.94 a second, at 320x240 of 640x480")


def test_the_view_sends_one_batch_per_field_shown_and_says_so() -> None:
    rates = ViewRates(field_hz=2.0)
    assert rates.send_period_s == 0.5
    assert "sent to the viewer 2 times a second" in rates.describe(59.94, 640, 480)


def test_the_overlay_is_the_matchers_window_the_target_and_the_fov_frame() -> None:
    meta = _meta()
    f_px = 24.5 / (OPTICS.sensor_width_mm / OPTICS.width_px)
    size = template_px(OPTICS, 24.5, 0.04, 1.489)
    assert size == pytest.approx(0.04 / 1.489 * f_px)
    overlay = field_overlay(meta, _match(400.0), 380.0, OPTICS, search_margin_deg=2.0,
                            template_px=size, scale=2)
    assert overlay.fov_half_deg == pytest.approx(fov_deg(24.5, OPTICS.sensor_width_mm) / 2)
    # The frame is the field's edges: +-FOV/2 from the centre.
    assert overlay.frame.corners()[0] == pytest.approx((-0.5 / 2, -0.5 / 2), abs=0.01)
    assert overlay.frame.half_w * 2 == 320
    assert overlay.target is not None and overlay.target.cx == 200.0
    assert overlay.target.half_w == pytest.approx(size / 4)
    window = overlay.window
    assert window is not None and window.cx == 190.0  # where the previous match was
    margin = math.radians(2.0) * f_px / 2
    assert window.half_w == pytest.approx(size / 4 + margin)
    lost = field_overlay(meta, _match(400.0, lost=True), None, OPTICS, search_margin_deg=2.0,
                         template_px=size, scale=2)
    assert lost.target is None and lost.window is None


def test_the_exposure_end_is_the_fields_hlc_time_less_its_readout() -> None:
    assert exposure_end_epoch_s(1_800_000_000.5, _meta()) == pytest.approx(1_800_000_000.496)


def test_the_target_is_reconstructed_once_per_stamp_from_the_head_record() -> None:
    """A head that tracks a 1 Hz sinusoid with the error the target's lead gives: the
    reconstruction pan(t) + error(t + T_V)/K_V is the target (an independent oracle: the
    target the record was made from)."""
    K_V, T_V = 0.9, 0.05
    t = np.arange(0, 2.0, 1 / 565)

    def target(s: np.ndarray) -> np.ndarray:
        return np.sin(2 * np.pi * s)

    pan = 0.8 * np.sin(2 * np.pi * (t - 0.1))
    # The error the head has at t is the one measured T_V before: K_V (target - pan) then.
    error = K_V * (target(t - T_V) - 0.8 * np.sin(2 * np.pi * (t - T_V - 0.1)))
    history = HeadHistory(window_s=3.0)
    got_t, got = [], []
    for i, ti in enumerate(t):
        history.add(HeadRecord(stamp_s=float(ti), seq=i, pan_deg=float(pan[i]),
                               visual_error_deg=float(error[i]), visual_error_age_s=0.0,
                               increment_deg=0.0, tracking=True))
        if i % 50 == 0:
            new_t, new = history.new_target(T_V, K_V)
            got_t += list(new_t)
            got += list(new)
    assert np.all(np.diff(got_t) > 0)  # each stamp once
    assert len(got_t) > 0.9 * len(t)
    assert np.max(np.abs(np.array(got) - target(np.array(got_t)))) < 0.02
    p50, p99 = history.period_ms() or (0.0, 0.0)
    assert p50 == pytest.approx(1000 / 565, rel=1e-6) and p99 == pytest.approx(p50)


def _record(t_s: float, pan_deg: float, error_deg: float) -> tuple[float, HeadRecord]:
    return t_s, HeadRecord(stamp_s=t_s - 100.0, seq=0, pan_deg=pan_deg,
                           visual_error_deg=error_deg, visual_error_age_s=0.0,
                           increment_deg=0.0, tracking=True)


STATUS = ("**services** ● world · ○ DOWN vision\n\n**delay** exposure end → sent: 5 ms\n\n"
          "**view** fields shown: at most 1 of "
          "59.94\n\n**on the field** red the ±FOV/2 frame\n\n**head loop** period p50 "
          "1.77 ms\n\nno label here")


def _frame(now_s: float, *, records: list[tuple[float, HeadRecord]], field: bool,
           target: list[tuple[float, float]] | None = None) -> Frame:
    meta = _meta()
    overlay = (field_overlay(meta, _match(400.0), 380.0, OPTICS, search_margin_deg=2.0,
                             template_px=20.0, scale=2) if field else None)
    return Frame(now_epoch_s=now_s,
                 field_image=np.zeros((240, 320), np.uint8) if field else None,
                 field_epoch_s=now_s - 0.2 if field else None,
                 exposure_end_epoch_s=now_s - 0.25 if field else None, overlay=overlay,
                 records=records, target=target or [], status_markdown=STATUS,
                 focal_mm=24.5 if field else None,
                 rates_line=ViewRates().brief(59.94, 640, 480) if field else "")


def test_a_page_event_holds_the_field_its_exposure_and_the_plots_as_json() -> None:
    feed = PageFeed(window_s=20.0)
    t = 1_800_000_000.0
    before = feed.event(_frame(t, records=[_record(t - 1.0, 0.5, 0.1)], field=False), None)
    assert before["field"] is None and not before["new_field"]
    # No field shown yet: its +-FOV/2 is not known, and not made up.
    assert before["plots"]["head"]["fov_half_deg"] == [None]
    jpeg = b"\xff\xd8\xff fake jpeg bytes"
    event = feed.event(_frame(t + 1.0, records=[_record(t + 0.5, 1.25, -0.2)], field=True,
                              target=[(t + 0.4, 1.3)]), jpeg)
    assert event["seq"] == 2 and event["new_field"]
    field = event["field"]
    assert field["image"].startswith("data:image/jpeg;base64,")
    assert base64.b64decode(field["image"].split(",", 1)[1]) == jpeg
    assert field["exposure_end_epoch_s"] == t + 1.0 - 0.25
    assert field["sent_delay_ms"] == 250
    half = fov_deg(24.5, OPTICS.sensor_width_mm) / 2
    assert field["fov_half_deg"] == pytest.approx(half)
    head = event["plots"]["head"]
    assert head["t"] == [t - 1.0, t + 0.5]  # the whole window, not only what is new
    assert head["pan_deg"] == [0.5, 1.25] and head["visual_error_deg"] == [0.1, -0.2]
    assert head["fov_half_deg"] == [None, round(half, 4)]
    assert event["plots"]["target"] == {"t": [t + 0.4], "target_deg": [1.3]}
    assert event["plots"]["focal"] == {"t": [t + 0.75], "focal_mm": [24.5]}
    assert event["rates"] == "1 field/s of 59.94, 320x240 of 640x480; head record 25 Hz of 565"
    # What the page shows elsewhere (its footer, its legend) is not in its status list.
    assert event["status"] == [["services", "● world · ○ DOWN vision"],
                               ["head loop", "period p50 1.77 ms"], ["", "no label here"]]
    json.dumps(event, allow_nan=False)  # strict JSON: the browser's JSON.parse takes it


def test_a_page_event_keeps_the_last_field_and_only_the_window() -> None:
    feed = PageFeed(window_s=20.0)
    t = 1_800_000_000.0
    feed.event(_frame(t, records=[_record(t - 0.1, 0.0, 0.0)], field=True), b"\x89PNG...")
    later = feed.event(_frame(t + 15.0, records=[_record(t + 14.9, 2.0, 0.0)], field=False),
                       None)
    assert not later["new_field"]
    assert later["field"]["exposure_end_epoch_s"] == t - 0.25  # still shown, and how old
    assert later["field"]["image"].startswith("data:image/png;base64,")
    assert later["plots"]["head"]["t"] == [t - 0.1, t + 14.9]
    last = feed.event(_frame(t + 21.0, records=[], field=False), None)
    assert last["plots"]["head"]["t"] == [t + 14.9]  # older than 20 s: gone
    assert last["plots"]["focal"]["t"] == []
    assert last["rates"] == ViewRates().brief(59.94, 640, 480)  # the last field's


def test_the_status_text_is_read_as_labelled_lines() -> None:
    parts = status_parts(STATUS)
    assert parts[0] == ("services", "● world · ○ DOWN vision")
    assert (STATUS_SHOWN, "fields shown: at most 1 of 59.94") in parts
    assert (STATUS_OVERLAY, "red the ±FOV/2 frame") in parts
    assert parts[-1] == ("", "no label here")
    assert status_parts("") == []
