"""A polled inbox never holds up its session (issue 17), against a real router and a real
head controller: the zoom controller takes the head's 565 Hz record polled, once a
decision, and asks head/zoom between. With Zenoh's default channel (a FIFO of 256 that
blocks the session's receiving thread when full), one decision that took longer than 256
records (0.45 s: a loaded machine) left the head's reply to the next head/zoom queued
behind records nobody took while the controller waited for it: it timed out, and so did
every zoom after, while the records piled up faster than a cycle took them."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgspec
import pytest

from protocol.config import load_config
from protocol.keys import Keys
from protocol.messages import HeadRecord
from services.client import open_client
from services.params import QueryError
from services.runner import ServiceContext, run_service
from tests.conftest import StartService

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(90)]
KEYS = Keys()
CYCLE_S = 0.1  # the zoom controller's
STALL_S = 1.0  # one slow decision: 565 records arrive meanwhile


def test_a_taker_that_fell_behind_still_hears_its_answers(
        start_service: StartService, endpoint: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FIXLAB_HOME", str(tmp_path / "home"))
    start_service("router", "--listen", endpoint)
    open_client(endpoint, timeout_s=30.0).close()  # (the router is up: the services connect)
    head = start_service("head-controller", "--connect", endpoint)
    # This test's own service on the runner every service runs on, as the zoom controller.
    contexts: list[ServiceContext] = []
    stop = threading.Event()
    config = msgspec.structs.replace(load_config(None), connect=(endpoint,))
    service = threading.Thread(target=run_service, args=("zoom-test", config, contexts.append),
                               kwargs={"stop": stop}, daemon=True)
    service.start()
    try:
        deadline = time.monotonic() + 30.0
        while not contexts or not contexts[0].is_alive(KEYS.alive("head-controller")):
            assert time.monotonic() < deadline, head.log()
            time.sleep(0.2)
        context = contexts[0]
        records = context.take(KEYS.head_record, HeadRecord)
        seqs: list[int] = []
        waits_s: list[float | None] = []  # each zoom's wait for the head (None: no answer)

        def decide(taking_s: float) -> None:
            seqs.extend(r.message.seq for r in records.all())
            time.sleep(taking_s)  # the decision's own time
            asked_s = time.monotonic()
            try:
                context.ask(KEYS.head_zoom, {"focal_mm": "24.5"}, timeout_s=2.0)
                waits_s.append(time.monotonic() - asked_s)
            except QueryError:
                waits_s.append(None)

        for taking_s in [0.0] * 5 + [STALL_S] + [0.0] * 8:
            decide(taking_s)
            time.sleep(CYCLE_S)
        time.sleep(0.2)
        seqs.extend(r.message.seq for r in records.all())
    finally:
        stop.set()
        service.join(10.0)
    assert None not in waits_s, f"zooms unanswered after the slow decision: {waits_s}"
    assert max(w for w in waits_s if w is not None) < 0.5, waits_s
    # Every record the head sent while the slow decision and its catch-up went on was taken.
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "records were dropped"
    assert len(seqs) > 565 * STALL_S
