"""The world service as a real process over a real router: what it publishes, and how it
takes good and bad commands."""

import threading
import time
from collections import Counter

import pytest
import zenoh

from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import (
    ArcSetpoint,
    CameraField,
    EncoderSample,
    PanCommand,
    TruthSample,
    WorldEvent,
    ZoomCommand,
)
from services.client import alive_services, open_client
from tests.conftest import StartService, fixlab_processes

pytestmark = pytest.mark.e2e
KEYS = Keys()


class Listener:
    """Counts and keeps the newest message of each world stream."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.counts: Counter[str] = Counter()
        self.truth: TruthSample | None = None
        self.encoder: EncoderSample | None = None
        self.field: tuple[CameraField, bytes] | None = None
        self.events: list[WorldEvent] = []
        self.subscribers = [
            session.declare_subscriber(KEYS.world_truth, self._truth),
            session.declare_subscriber(KEYS.world_encoder, self._encoder),
            session.declare_subscriber(KEYS.world_field, self._field),
            session.declare_subscriber(KEYS.world_events, self._event),
        ]

    def _truth(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.counts["truth"] += 1
            self.truth = decode(sample.payload.to_bytes(), TruthSample)

    def _encoder(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.counts["encoder"] += 1
            self.encoder = decode(sample.payload.to_bytes(), EncoderSample)

    def _field(self, sample: zenoh.Sample) -> None:
        assert sample.attachment is not None
        meta = decode(sample.attachment.to_bytes(), CameraField)
        with self.lock:
            self.counts["field"] += 1
            # On one host Zenoh carries payloads over 3 KB in shared memory (the default in
            # the world, the router and here), with nothing in the services' code about it.
            self.counts["field by shared memory"] += sample.payload.as_shm() is not None
            self.field = (meta, sample.payload.to_bytes())

    def _event(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.events.append(decode(sample.payload.to_bytes(), WorldEvent))

    def wait_for(self, what: str, predicate, timeout_s: float = 10.0) -> None:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.02)


def test_world_service(start_service: StartService, endpoint: str) -> None:
    router = start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    world = start_service("world", "--connect", endpoint, "--clock-offset-s", "100")
    try:
        listener = Listener(client)
        deadline = time.monotonic() + 30
        while "world" not in alive_services(client, KEYS):
            assert time.monotonic() < deadline and world.proc.poll() is None, world.log()
            time.sleep(0.1)
        listener.wait_for("a field", lambda: listener.field is not None)
        with listener.lock:
            listener.counts.clear()
        time.sleep(2.0)
        with listener.lock:
            counts = dict(listener.counts)
        # Loose bounds: this checks the service publishes at its rates, not this machine's
        # timing (bench/bench_world.py measures that).
        assert counts["encoder"] == pytest.approx(2 * 565, rel=0.2)
        assert counts["truth"] == pytest.approx(counts["encoder"] / 5, rel=0.1)  # 113 Hz
        assert counts["field"] == pytest.approx(2 * 59.94, rel=0.2)
        # (all of them on an idle machine; a field finding the shared-memory pool still full
        # under load goes by the network: seen for 1 of 120)
        assert counts["field by shared memory"] >= 0.95 * counts["field"], counts
        assert listener.field is not None and listener.encoder is not None
        meta, pixels = listener.field
        assert len(pixels) == meta.width_px * meta.height_px == 640 * 480
        assert meta.renderer in ("projection", "sapien") and meta.focal_mm == 24.5
        assert meta.exposure_end_s - meta.exposure_start_s == pytest.approx(1 / 59.94, rel=1e-3)
        assert meta.exposure_end_s > time.monotonic() + 50  # the world clock's +100 s offset
        assert f"renderer: {meta.renderer}" in world.log()

        # Arc setpoints move the target (a stream at 10 deg/s: the world refuses a jump
        # beyond the arm's joint rates); a zoom changes the fields' focal length.
        for i in range(1, 31):
            client.put(KEYS.world_cmd_arc, encode(ArcSetpoint(stamp_s=0, seq=i, arc_deg=0.1 * i,
                                                              radius_m=1.34)))
            time.sleep(0.01)
        client.put(KEYS.world_cmd_zoom, encode(ZoomCommand(stamp_s=0, seq=0, focal_mm=39.8)))
        listener.wait_for("the target at 3 deg", lambda: listener.truth is not None
                          and abs(listener.truth.target_deg - 3.0) < 0.01)
        listener.wait_for("a 39.8 mm field", lambda: listener.field is not None
                          and listener.field[0].focal_mm == 39.8)

        # Bad commands are refused and said; malformed ones are only logged; the world goes on.
        client.put(KEYS.world_cmd_zoom, encode(ZoomCommand(stamp_s=0, seq=1, focal_mm=900.0)))
        client.put(KEYS.world_cmd_arc, encode(ArcSetpoint(stamp_s=0, seq=1, arc_deg=80.0,
                                                          radius_m=1.34)))
        client.put(KEYS.world_cmd_pan, b"{not json")
        listener.wait_for("two refusals", lambda: sum(
            e.kind == "refused" for e in listener.events) == 2)
        assert listener.field is not None and listener.field[0].focal_mm == 39.8
        assert listener.truth is not None and abs(listener.truth.target_deg - 3.0) < 0.01

        # Pan commands move the encoder; when they stop, the dead-man stop is announced.
        for i in range(30):
            client.put(KEYS.world_cmd_pan, encode(PanCommand(stamp_s=0, seq=i,
                                                             increment_deg=0.05)))
            time.sleep(0.01)
        listener.wait_for("the dead-man stop", lambda: any(
            e.kind == "dead_man" for e in listener.events))
        assert listener.encoder is not None and listener.encoder.pan_deg > 0.5
        assert "malformed payload on fixlab/world/cmd/pan" in world.log()
        assert world.proc.poll() is None
    finally:
        client.close()
    assert world.stop() == 0, world.log()
    assert "stopped cleanly" in world.log() and "real-time factor" in world.log()
    assert router.stop() == 0
    assert fixlab_processes(endpoint) == []
