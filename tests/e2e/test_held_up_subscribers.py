"""A subscriber held up never holds up its session, nor the lab, over a real router.

zenoh-python runs a callback subscriber's Python callback on a thread of its own, behind
Zenoh's default FIFO of 256 samples. When the callback is held up (here: it waits on an
event, or another thread holds the interpreter), the FIFO fills and the session's
receiving thread waits on it; the router, unable to push to that link (Block, reliable, as
every lab publisher sends), holds what it routes (to every subscriber) for up to
`wait_before_close` (5 s), then closes the link ("Unable to push non droppable network
message ... Closing transport"). services.bus.Drain (the run client's and the recorder's
subscribers) takes samples into a FIFO of its own, in Rust, drained by a thread of ours.

The recorder tells its own link closing from its client going away."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from protocol.codec import decode
from protocol.keys import Keys
from protocol.messages import SessionInfo
from services.client import error_text, open_client, query
from tests.conftest import REPO, StartService

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(120)]
KEYS = Keys()
FIELD_BYTES = 300_000  # a 640 x 480 camera field (the lab's largest message)
FIELD_HZ = 59.94
HOLD_S = 12.0  # the socket buffers fill (about 2 s of fields), then the router waits 5 s
HELD_AFTER = 30  # samples heard before the hold begins

# The held-up subscriber, in a process of its own (a thread holding its interpreter must
# not hold up the test's publisher). It prints one JSON line when told to stop.
HELD_UP = """
import json, sys, threading, time
import zenoh
from services.bus import FIELDS_DRAIN_CAPACITY, Drain, watch_router_links
from services.client import open_client

endpoint, key, way, hold, hold_s, held_after = sys.argv[1:]
hold_s, held_after = float(hold_s), int(held_after)
session = open_client(endpoint, timeout_s=15)
lost, full, seqs = [], [], []
links = watch_router_links(session, lost.append)
release = threading.Event()

def hog():  # the interpreter busy elsewhere: this thread keeps the GIL for hold_s
    sys.setswitchinterval(hold_s)
    began = time.monotonic()
    while time.monotonic() - began < hold_s:
        pass
    sys.setswitchinterval(0.005)

def consume(sample):
    seqs.append(int.from_bytes(sample.payload.to_bytes()[:8], "little"))
    if len(seqs) == held_after:
        if hold == "consumer":
            release.wait(hold_s)
        else:
            threading.Thread(target=hog).start()

if way == "callback":
    subscriber = session.declare_subscriber(key, consume)
else:
    subscriber = Drain(key, session.declare_subscriber(
        key, zenoh.handlers.FifoChannel(FIELDS_DRAIN_CAPACITY)), consume,
        capacity=FIELDS_DRAIN_CAPACITY, on_full=full.append)
print("ready", flush=True)
sys.stdin.readline()
links.undeclare()
subscriber.undeclare()
print(json.dumps({"seqs": seqs, "links_lost": lost, "full": full}), flush=True)
session.close()
"""


@dataclass
class Heard:
    """What one subscriber heard: sequence numbers and their arrival (monotonic)."""

    seqs: list[int] = field(default_factory=list)
    arrived_s: list[float] = field(default_factory=list)

    def add(self, sample: zenoh.Sample) -> None:
        self.seqs.append(int.from_bytes(sample.payload.to_bytes()[:8], "little"))
        self.arrived_s.append(time.monotonic())

    def longest_silence_s(self) -> float:
        return max(b - a for a, b in zip(self.arrived_s, self.arrived_s[1:], strict=False))


@dataclass
class Outcome:
    sent: int
    worst_put_s: float  # the publisher's longest wait in put (Block)
    healthy: Heard  # a subscriber that was never held up
    held: dict[str, list[int] | list[str]]  # what the held-up one said
    router_log: str

    @property
    def held_seqs(self) -> list[int]:
        return [int(s) for s in self.held["seqs"]]


def _publish(publisher: zenoh.Publisher, duration_s: float) -> tuple[int, float]:
    """Fields at FIELD_HZ for duration_s, numbered: how many, and the longest put."""
    padding = b"f" * (FIELD_BYTES - 8)
    began, sent, worst_s = time.monotonic(), 0, 0.0
    while time.monotonic() - began < duration_s:
        put_s = time.monotonic()
        publisher.put(sent.to_bytes(8, "little") + padding)
        worst_s = max(worst_s, time.monotonic() - put_s)
        sent += 1
        time.sleep(max(0.0, began + sent / FIELD_HZ - time.monotonic()))
    return sent, worst_s


@pytest.fixture
def router(start_service: StartService, endpoint: str) -> Iterator[str]:
    router = start_service("router", "--listen", endpoint)
    open_client(endpoint, timeout_s=30.0).close()
    yield router.log_path.as_posix()


def _held_up_run(endpoint: str, router_log: str, way: str, hold: str) -> Outcome:
    key = "heldup/field"
    child = subprocess.Popen(
        [sys.executable, "-c", HELD_UP, endpoint, key, way, hold, str(HOLD_S),
         str(HELD_AFTER)], cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    session = open_client(endpoint, timeout_s=15.0)
    try:
        assert child.stdout is not None and child.stdin is not None
        assert child.stdout.readline().strip() == "ready"
        healthy = Heard()
        session.declare_subscriber(key, healthy.add)
        publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE)
        time.sleep(1.0)  # (the subscribers are known to the router)
        sent, worst_put_s = _publish(publisher, HOLD_S + 4.0)
        time.sleep(2.0)  # what was held up is taken, a closed link re-opened
        out, _ = child.communicate("stop\n", timeout=30)
        held = json.loads(out.strip().splitlines()[-1])
    finally:
        if child.poll() is None:
            child.kill()
        session.close()
    return Outcome(sent, worst_put_s, healthy, held, Path(router_log).read_text())


# A guard on Zenoh's own behaviour (the reason for Drain), and the second way of holding up:
# slow (19 s each), so the default suite keeps the fix's two tests.
@pytest.mark.slow
def test_zenohs_callback_subscriber_held_up_stalls_the_lab_and_loses_its_link(
        router: str, endpoint: str) -> None:
    """What happens without Drain: the reason for it (and a guard that Zenoh still does
    this: if it stops, Drain may not be needed)."""
    outcome = _held_up_run(endpoint, router, "callback", "consumer")
    assert outcome.held["links_lost"], (outcome.healthy.longest_silence_s(), outcome.router_log)
    assert "Unable to push non droppable network message" in outcome.router_log
    assert len(outcome.held_seqs) < outcome.sent  # what it was sent meanwhile is lost
    # Everyone waited with it: the healthy subscriber and the publisher.
    assert outcome.healthy.longest_silence_s() > 3.0
    assert outcome.worst_put_s > 3.0


@pytest.mark.parametrize("hold", ["consumer", pytest.param("gil", marks=pytest.mark.slow)])
def test_a_drained_subscriber_held_up_holds_up_nothing(router: str, endpoint: str,
                                                       hold: str) -> None:
    outcome = _held_up_run(endpoint, router, "drain", hold)
    assert outcome.held["links_lost"] == [], outcome.router_log[-2000:]
    assert outcome.held_seqs == list(range(outcome.sent)), "the held-up subscriber lost some"
    assert outcome.held["full"] == []  # (12 s of fields fit in FIELDS_DRAIN_CAPACITY)
    assert outcome.healthy.seqs == list(range(outcome.sent))
    assert outcome.healthy.longest_silence_s() < 1.5  # (a field every 17 ms; load)
    assert outcome.worst_put_s < 1.5


def test_the_recorder_says_its_own_link_went_not_its_client(
        start_service: StartService, endpoint: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A recorder stopped (SIGSTOP: the soak's tracemalloc, a loaded machine) while the lab
    sends it more than its link holds: the router closes the recorder's link, and the
    recorder sees every token vanish at once, its client's among them. Its session fails
    as the recorder's own link lost, not as the client gone (the client lives)."""
    monkeypatch.setenv("FIXLAB_HOME", str(tmp_path / "home"))
    start_service("router", "--listen", endpoint)
    recorder = start_service("recorder", "--connect", endpoint)
    client = open_client(endpoint, timeout_s=30.0)
    try:
        recorder.wait_alive(client, KEYS, 30)
        statuses: list[SessionInfo] = []
        client.declare_subscriber(KEYS.recorder_status, lambda sample: statuses.append(
            decode(sample.payload.to_bytes(), SessionInfo)))
        token = client.liveliness().declare_token(KEYS.recorder_client("held-1"))
        answers = query(client, f"{KEYS.recorder_start}?name=held;experiment={{}};"
                        "client=held-1", timeout_s=10)
        assert answers and answers[0].ok is not None, recorder.log()
        name = decode(answers[0].ok, SessionInfo).name
        # A stream under the prefix that the recorder taps (`**`), at the fields' rate.
        publisher = client.declare_publisher(
            f"{KEYS.prefix}/test/blob", congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        recorder.proc.send_signal(signal.SIGSTOP)
        try:
            sender = threading.Thread(target=_publish, args=(publisher, HOLD_S))
            sender.start()
            sender.join()
        finally:
            recorder.proc.send_signal(signal.SIGCONT)
        deadline = time.monotonic() + 20
        while not any(s.name == name and s.state != "recording" for s in statuses):
            if time.monotonic() > deadline:  # (its word may have gone with its link)
                break
            time.sleep(0.2)
        late = query(client, f"{KEYS.recorder_stop}?name={name};outcome=completed",
                     timeout_s=10)
        assert late and late[0].error is not None, "the session was still open"
        said = error_text(late[0].error)
        assert f"session {name} already ended: failed (the recorder lost its link to the " \
               "router at " in said, recorder.log()[-3000:]
        assert "client" not in said
        # The recorder goes on: its next session opens (over the link it made again).
        again = query(client, f"{KEYS.recorder_start}?name=after;experiment={{}}",
                      timeout_s=10)
        assert again and again[0].ok is not None, recorder.log()[-3000:]
        del token
    finally:
        client.close()
