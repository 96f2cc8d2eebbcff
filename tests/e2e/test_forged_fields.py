"""Forged fields and readings from a foreign Zenoh client against real services: vision
survives any camera field and says what it skipped; the head ignores visual errors and
encoder readings that cannot be real, and says so on head/events."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import (
    EncoderSample,
    HeadEvent,
    HeadRecord,
    TruthSample,
    VisionError,
)
from services.client import alive_services, open_client
from tests.conftest import ServiceProcess, StartService
from tests.services.test_vision_fields import meta

pytestmark = pytest.mark.e2e
KEYS = Keys()


def wait_for(what: str, predicate: Callable[[], bool], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def up(client: zenoh.Session, services: list[ServiceProcess], names: set[str]) -> None:
    deadline = time.monotonic() + 60
    while not names <= alive_services(client, KEYS):
        assert time.monotonic() < deadline, [s.log() for s in services]
        assert all(s.proc.poll() is None for s in services), [s.log() for s in services]
        time.sleep(0.1)


def field(**changes: object) -> bytes:
    return encode(meta(**changes))


def test_vision_survives_bad_fields(start_service: StartService, endpoint: str) -> None:
    """Before: a 0x0 field (IndexError) or one at focal_mm 5 (ValueError) stopped vision."""
    start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    vision = start_service("vision", "--connect", endpoint)
    errors: list[VisionError] = []
    try:
        client.declare_subscriber(KEYS.vision_error, lambda s: errors.append(
            decode(s.payload.to_bytes(), VisionError)))
        up(client, [vision], {"vision"})
        blank = bytes(640 * 480)
        for pixels, attachment in [(b"", field(width_px=0, height_px=0)),
                                   (blank, field(focal_mm=5.0)),
                                   (blank[:1000], field()),
                                   (bytes(100 * 100), field(width_px=100, height_px=100)),
                                   (blank, b'{"stamp_s": 1, "se'),
                                   (blank, None)]:
            client.put(KEYS.world_field, pixels, attachment=attachment)
            time.sleep(0.05)
        client.put(KEYS.world_field, blank, attachment=field(seq=2))  # a good (empty) field
        wait_for("the good field's visual error", lambda: len(errors) == 1)
        assert errors[0].lost and errors[0].field_seq == 2
        assert vision.proc.poll() is None
        assert "vision" in alive_services(client, KEYS)
        # Said three times a second, then counted: one more bad field a second later
        # brings the count of the rest.
        time.sleep(1.1)
        client.put(KEYS.world_field, b"", attachment=field(width_px=0, height_px=0))
        wait_for("the count of bad fields", lambda: "more bad camera fields skipped" in
                 vision.log(), timeout_s=10)
        log = vision.log()
        assert log.count("bad camera field skipped (") == 3
        assert vision.proc.poll() is None
    finally:
        client.close()
    assert vision.stop() == 0


def test_the_head_ignores_readings_that_cannot_be_real(start_service: StartService,
                                                       endpoint: str) -> None:
    """Before: a forged visual error of 25 deg at 60 Hz drove the pan from -90 to +65 deg
    in 1 s, and a forged encoder reading of 1e300 was taken."""
    start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    services = [start_service("world", "--connect", endpoint),
                start_service("head-controller", "--connect", endpoint)]
    lock = threading.Lock()
    pans: list[float] = []
    records: list[HeadRecord] = []
    events: list[HeadEvent] = []

    def keep(into: list, item: object) -> None:  # type: ignore[type-arg]
        with lock:
            into.append(item)

    try:
        # (the world's truth: this client's own forged encoder readings come back to it)
        client.declare_subscriber(KEYS.world_truth, lambda s: keep(
            pans, decode(s.payload.to_bytes(), TruthSample).pan_deg))
        client.declare_subscriber(KEYS.head_record, lambda s: keep(
            records, decode(s.payload.to_bytes(), HeadRecord)))
        client.declare_subscriber(KEYS.head_events, lambda s: keep(
            events, decode(s.payload.to_bytes(), HeadEvent)))
        up(client, services, {"world", "head-controller"})
        wait_for("head records", lambda: len(records) > 10)
        for i in range(60):  # 1 s at 60 Hz
            client.put(KEYS.vision_error, encode(VisionError(
                stamp_s=0.0, seq=i, visual_error_deg=25.0, score=0.99, lost=False,
                exposure_s=0.0, processing_s=0.0005, field_seq=i, focal_mm=24.5, u_px=0.0)))
            if i % 10 == 0:
                client.put(KEYS.world_encoder, encode(EncoderSample(stamp_s=0.0, seq=i,
                                                                    pan_deg=1e300)))
            time.sleep(1 / 60)
        time.sleep(0.3)
        with lock:
            ignored = [e.detail for e in events if e.kind == "ignored"]
            assert max(abs(p) for p in pans) < 0.5, max(abs(p) for p in pans)
            assert all(abs(r.pan_deg) < 0.5 for r in records)
            assert not any(r.tracking for r in records)
        assert any("beyond half the field of view" in d for d in ignored), ignored
        assert any("1e+300 deg ignored" in d for d in ignored), ignored
        assert len(ignored) <= 10  # a few a second of each kind and a count
        assert all(s.proc.poll() is None for s in services)
    finally:
        client.close()
