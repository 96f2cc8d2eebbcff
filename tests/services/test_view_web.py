"""`fixlab view`'s own page over real loopback sockets: the page, its event stream (one JSON
event per Frame), and a slow browser, which gets the newest event instead of a queue while
`show` never waits for it."""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.error
import urllib.request
from typing import Any

import cv2
import numpy as np
import pytest

from protocol.messages import CameraField, HeadRecord, Optics
from services.view_core import Frame, field_overlay
from services.view_web import Mailbox, WebSink, encode_field
from tests.conftest import free_port

OPTICS = Optics()


def _frame(now_s: float, n_records: int = 25) -> Frame:
    meta = CameraField(stamp_s=1.0, seq=0, exposure_start_s=0.98, exposure_end_s=0.9967,
                       width_px=640, height_px=480, focal_mm=24.5, renderer="projection",
                       sub_steps=9, readout_s=0.004)
    noise = np.random.default_rng(0).integers(0, 255, (240, 320), dtype=np.uint8)
    records = [(now_s - 1 + i / n_records,
                HeadRecord(stamp_s=float(i), seq=i, pan_deg=0.1 * i, visual_error_deg=0.01,
                           visual_error_age_s=0.0, increment_deg=0.0, tracking=True))
               for i in range(n_records)]
    return Frame(now_epoch_s=now_s, field_image=noise, field_epoch_s=now_s - 0.1,
                 exposure_end_epoch_s=now_s - 0.104,
                 overlay=field_overlay(meta, None, None, OPTICS, search_margin_deg=2.0,
                                       template_px=20.0, scale=2),
                 records=records, target=[], status_markdown="**services** ● world",
                 focal_mm=24.5, rates_line="1 field/s of 59.94")


def test_a_mailbox_keeps_only_the_newest_event_and_counts_the_rest_dropped() -> None:
    box = Mailbox()
    assert box.take(0.01) is None
    for n in range(5):
        box.put(b"event %d" % n)
    assert box.take(0.01) == b"event 4" and box.dropped == 4
    assert box.take(0.01) is None  # taken: nothing is sent twice
    got: list[bytes | None] = []
    waiter = threading.Thread(target=lambda: got.append(box.take(5.0)))
    waiter.start()
    box.put(b"event 5")  # wakes the browser's thread at once
    waiter.join(5.0)
    assert got == [b"event 5"]
    box.close()
    assert box.take(5.0) is None  # a closed mailbox does not wait


def test_the_field_is_sent_as_a_jpeg_with_the_overlay_drawn_in() -> None:
    data = encode_field(_frame(1_800_000_000.0))
    assert data is not None and data[:3] == b"\xff\xd8\xff"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (240, 320, 3)
    # The +-FOV/2 frame is the field's edge: red (BGR) in the first column.
    assert image[120, 0, 2] > 150 and image[120, 0, 1] < 120


def _read_events(sock: socket.socket, until_seq: int, timeout_s: float) -> list[dict[str, Any]]:
    sock.settimeout(timeout_s)
    buffer, events = b"", list[dict[str, Any]]()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        buffer += sock.recv(1 << 16)
        while b"\n\n" in buffer:
            block, buffer = buffer.split(b"\n\n", 1)
            for line in block.split(b"\n"):
                if line.startswith(b"data: "):
                    events.append(json.loads(line[6:]))
        if events and events[-1]["seq"] >= until_seq:
            return events
    raise TimeoutError(f"no event {until_seq} in {timeout_s:g} s ({len(events)} read)")


def _connect(port: int, rcvbuf: int | None = None) -> socket.socket:
    sock = socket.socket()
    if rcvbuf is not None:  # set before connecting: the window is agreed then
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    sock.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    return sock


def _wait_browsers(sink: WebSink, n: int) -> None:
    deadline = time.monotonic() + 10
    while sink.browsers < n:
        assert time.monotonic() < deadline, "the browser did not connect"
        time.sleep(0.01)


def test_the_page_and_its_event_stream_over_loopback() -> None:
    sink = WebSink(free_port(), prefix="<lab>")
    try:
        with urllib.request.urlopen(sink.url, timeout=10) as answer:
            page = answer.read().decode()
            assert answer.headers["Content-Type"].startswith("text/html")
        assert "fixlab view · &lt;lab&gt;" in page  # autoescaped
        assert 'new EventSource("events")' in page and "https://" not in page  # offline
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(sink.url + "nothing", timeout=10)
        t = time.time()
        sink.show(_frame(t))  # before any browser: kept for the first one
        sock = _connect(int(sink.url.rsplit(":", 1)[1].strip("/")))
        try:
            first = _read_events(sock, 1, 10)
            assert first[-1]["field"]["exposure_end_epoch_s"] == t - 0.104
            _wait_browsers(sink, 1)
            sink.show(_frame(t + 1))
            second = _read_events(sock, 2, 10)
            assert second[-1]["seq"] == 2 and len(second[-1]["plots"]["head"]["t"]) == 50
        finally:
            sock.close()
    finally:
        sink.close()


def test_a_slow_browser_gets_the_newest_event_and_show_never_waits_for_it() -> None:
    sink = WebSink(free_port(), prefix="fixlab")
    port = int(sink.url.rsplit(":", 1)[1].strip("/"))
    slow = _connect(port, rcvbuf=4096)  # reads nothing until the end: its buffers fill
    try:
        _wait_browsers(sink, 1)
        t = time.time()
        shows_s = []
        for n in range(60):
            started = time.perf_counter()
            sink.show(_frame(t + n, n_records=200))
            shows_s.append(time.perf_counter() - started)
        # Each event is ~40 kB: 60 would be 2.4 MB queued; the socket holds far less.
        assert max(shows_s) < 0.5, f"show waited for the browser ({max(shows_s):.2f} s)"
        events = _read_events(slow, 60, 30)
        assert events[-1]["seq"] == 60  # the newest reaches it
        assert len(events) < 60  # the ones it was too slow for were dropped, not queued
    finally:
        slow.close()
        sink.close()
