"""Forged commands from a foreign Zenoh client, as an attacker on the router would send them,
against a real world and head controller: the arm and the pan must stay within their
limits, and the world must say what it refused on world/events."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import (
    ArcSetpoint,
    EncoderSample,
    PanCommand,
    TruthSample,
    WorldEvent,
    WorldStatus,
)
from services.client import alive_services, open_client
from tests.conftest import StartService

pytestmark = pytest.mark.e2e
KEYS = Keys()


class Watch:
    """The world's truth, encoder and events as they arrive."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.truth: list[TruthSample] = []
        self.pan_deg: list[float] = []
        self.events: list[WorldEvent] = []
        self.status: list[WorldStatus] = []
        self._subscribers = [
            session.declare_subscriber(KEYS.world_truth, lambda s: self._add(
                self.truth, decode(s.payload.to_bytes(), TruthSample))),
            session.declare_subscriber(KEYS.world_encoder, lambda s: self._add(
                self.pan_deg, decode(s.payload.to_bytes(), EncoderSample).pan_deg)),
            session.declare_subscriber(KEYS.world_events, lambda s: self._add(
                self.events, decode(s.payload.to_bytes(), WorldEvent))),
            session.declare_subscriber(KEYS.world_status, lambda s: self._add(
                self.status, decode(s.payload.to_bytes(), WorldStatus))),
        ]

    def _add(self, into: list, item: object) -> None:  # type: ignore[type-arg]
        with self.lock:
            into.append(item)

    def refusals(self) -> list[str]:
        with self.lock:
            return [e.detail for e in self.events if e.kind == "refused"]

    def wait_for(self, what: str, predicate: Callable[[], bool], timeout_s: float = 20.0
                 ) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.02)


@pytest.fixture
def lab(start_service: StartService, endpoint: str) -> Iterator[tuple[zenoh.Session, Watch]]:
    """A router, the world and the head controller (holding: no vision runs, so it sends a
    zero command every cycle, as the real head does), and a foreign client."""
    start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    services = [start_service("world", "--connect", endpoint),
                start_service("head-controller", "--connect", endpoint)]
    try:
        watch = Watch(client)
        deadline = time.monotonic() + 60
        while not {"world", "head-controller"} <= alive_services(client, KEYS):
            assert time.monotonic() < deadline, [s.log() for s in services]
            assert all(s.proc.poll() is None for s in services), [s.log() for s in services]
            time.sleep(0.1)
        watch.wait_for("the world's truth", lambda: len(watch.truth) > 10)
        yield client, watch
        assert all(s.proc.poll() is None for s in services), [s.log() for s in services]
    finally:
        client.close()


def flood(client: zenoh.Session, key: str, message: Callable[[int], bytes], *, rate_hz: float,
          duration_s: float) -> int:
    """Put `message(i)` at `rate_hz` on average (catching up when late); how many were sent."""
    publisher = client.declare_publisher(key)
    start = time.monotonic()
    sent = 0
    while (now := time.monotonic() - start) < duration_s:
        while sent < now * rate_hz:
            publisher.put(message(sent))
            sent += 1
        time.sleep(0.0005)
    publisher.undeclare()
    return sent


def test_a_pan_flood_at_1_khz_does_not_slew_the_pan(lab: tuple[zenoh.Session, Watch]) -> None:
    """Before: 5.5 deg increments at 1 kHz (each within the motor's top speed) won over the
    head's commands and slewed the pan to its 90 deg stop."""
    client, watch = lab
    sent = flood(client, KEYS.world_cmd_pan, lambda i: encode(PanCommand(
        stamp_s=0.0, seq=i, increment_deg=5.5)), rate_hz=1000.0, duration_s=2.0)
    assert sent >= 1900
    watch.wait_for("the flood's refusal", lambda: any(
        "more than one sender" in r for r in watch.refusals()))
    time.sleep(0.3)
    with watch.lock:
        pans = list(watch.pan_deg)
        truths = [t.pan_deg for t in watch.truth]
    assert max(abs(p) for p in pans) < 30.0, max(abs(p) for p in pans)
    assert max(abs(p) for p in truths) < 30.0
    assert abs(pans[-1] - pans[-100]) < 0.5  # at rest
    # The head's own commands are taken again once the flood is over.
    watch.wait_for("the pan commands resumed", lambda: any(
        e.kind == "resumed" and "pan" in e.detail for e in watch.events))
    assert len(watch.refusals()) < 40  # a few a second and a count, not one per command


def test_arc_jumps_and_absurd_velocities_do_not_move_the_arm(
        lab: tuple[zenoh.Session, Watch]) -> None:
    """Before: a 15 deg setpoint jump moved the arm at 276 deg/s (the robot allows 44.8),
    and velocity_dps=1e300 threw the target 0.45 m off its radius."""
    client, watch = lab
    for seq, (arc_deg, velocity_dps) in enumerate([(15.0, 0.0), (0.0, 1e300), (0.0, 200.0)]):
        client.put(KEYS.world_cmd_arc, encode(ArcSetpoint(
            stamp_s=0.0, seq=seq, arc_deg=arc_deg, radius_m=1.34, velocity_dps=velocity_dps)))
        time.sleep(0.1)  # (the world takes the newest setpoint of a step)
    watch.wait_for("three refusals", lambda: len(watch.refusals()) >= 3)
    refusals = watch.refusals()
    assert not any("arriving" in r for r in refusals), refusals
    assert any("15 deg" in r and "50 ms" in r for r in refusals), refusals
    assert any("|velocity| <= 1000" in r for r in refusals), refusals
    assert any("speed limit" in r for r in refusals), refusals
    # ...and counted on world/status, where a run sees them and fails (services.outcome).
    watch.wait_for("the count on world/status", lambda: bool(watch.status) and (
        watch.status[-1].refused.get("arc", 0) >= 3))
    with watch.lock:
        start = len(watch.truth)
    time.sleep(1.0)
    with watch.lock:
        after = watch.truth[start:]
    assert len(after) > 20
    assert max(abs(t.target_deg) for t in after) < 0.05
    assert max(abs(t.radius_m - 1.34) for t in after) < 0.002
