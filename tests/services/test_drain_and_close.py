"""services.bus.Drain on a real Zenoh session of this process (no network: a peer that
listens nowhere delivers its own puts to its own subscribers), and the recorder's reasons
to end a session unasked (services.recorder.core.why_close), in the order they are said."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import zenoh

from services.bus import Drain, utc_clock
from services.recorder.core import CLIENT_GONE_GRACE_S, why_close


@pytest.fixture
def session() -> Iterator[zenoh.Session]:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    opened = zenoh.open(conf)
    yield opened
    opened.close()


def _wait_until(check: Callable[[], bool]) -> None:
    deadline = time.monotonic() + 5.0
    while not check():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_a_held_up_consumer_loses_nothing_and_a_full_channel_is_counted(
        session: zenoh.Session) -> None:
    capacity = 4
    release, first_taken = threading.Event(), threading.Event()
    taken: list[int] = []
    full: list[int] = []

    def consume(sample: zenoh.Sample) -> None:
        taken.append(sample.payload.to_bytes()[0])
        first_taken.set()
        release.wait(5.0)

    drain = Drain("t", session.declare_subscriber("t", zenoh.handlers.FifoChannel(capacity)),
                  consume, capacity=capacity, on_full=full.append)
    session.put("t", bytes([0]))
    _wait_until(first_taken.is_set)
    for i in range(1, capacity + 1):  # the channel fills while its consumer waits
        session.put("t", bytes([i]))
    release.set()
    _wait_until(lambda: len(taken) == capacity + 1)
    assert taken == list(range(capacity + 1))
    assert drain.full == 1 and full == [capacity]  # 5 in a row: it may have been full
    session.put("t", bytes([9]))  # one at a time again: not full
    _wait_until(lambda: len(taken) == capacity + 2)
    drain.undeclare()
    assert drain.full == 1


def test_undeclare_returns_once_what_was_received_is_consumed(session: zenoh.Session) -> None:
    release = threading.Event()
    taken: list[int] = []

    def consume(sample: zenoh.Sample) -> None:
        release.wait(5.0)
        taken.append(sample.payload.to_bytes()[0])

    drain = Drain("u", session.declare_subscriber("u", zenoh.handlers.FifoChannel(64)),
                  consume, capacity=64, on_full=lambda n: None)
    for i in range(10):
        session.put("u", bytes([i]))
    threading.Timer(0.3, release.set).start()
    drain.undeclare()  # (the consumer is held up meanwhile)
    assert taken == list(range(10))
    session.put("u", bytes([10]))  # undeclared: nothing more comes
    time.sleep(0.1)
    assert taken == list(range(10))


def test_a_consumer_that_raises_does_not_end_the_drain(session: zenoh.Session) -> None:
    taken: list[int] = []

    def consume(sample: zenoh.Sample) -> None:
        value = sample.payload.to_bytes()[0]
        if value == 1:
            raise ValueError("a bad sample")
        taken.append(value)

    drain = Drain("v", session.declare_subscriber("v", zenoh.handlers.FifoChannel(8)),
                  consume, capacity=8, on_full=lambda n: None)
    for i in range(3):
        session.put("v", bytes([i]))
    drain.undeclare()
    assert taken == [0, 2]


def test_the_first_true_reason_is_said() -> None:
    at = utc_clock(1797552000.25)  # 2026-12-18 00:00:00.250 UTC
    assert at == "00:00:00.250Z"

    def quiet(**reasons: Any) -> str | None:  # (the lab is not idle)
        return why_close(now_s=100.0, last_data_s=99.0, idle_close_s=10.0, **reasons)

    assert quiet(failure=None) is None
    # The recorder's own link, though its client's token went with it.
    link = quiet(failure=None, link_lost_at=at, client_gone_s=50.0)
    assert link is not None and link.startswith(
        "the recorder lost its link to the router at 00:00:00.250Z") and "client" not in link
    # A write failure is said first; drops before a client gone.
    assert quiet(failure="disk full", link_lost_at=at) == "disk full"
    dropped = quiet(failure=None, dropped=12, client_gone_s=50.0)
    assert dropped is not None and "dropped 12 samples" in dropped
    # A client's token gone is its going only once it stays gone a moment (the link's own
    # event may come after the tokens vanished).
    assert quiet(failure=None,
                 client_gone_s=100.0 - CLIENT_GONE_GRACE_S / 2) is None
    gone = quiet(failure=None, client_gone_s=100.0 - CLIENT_GONE_GRACE_S)
    assert gone is not None and "client that started it went away" in gone
    idle = why_close(now_s=100.0, last_data_s=80.0, idle_close_s=10.0, failure=None)
    assert idle == "no data for 10 s (the router or the lab went away)"
