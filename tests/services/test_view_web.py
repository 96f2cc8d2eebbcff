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
    box.put(b"event 5")
    assert box.take(0.05) is None  # the browser has not acknowledged event 4: it waits
    got: list[bytes | None] = []
    waiter = threading.Thread(target=lambda: got.append(box.take(5.0)))
    waiter.start()
    box.ack()  # wakes the browser's thread at once
    waiter.join(5.0)
    assert got == [b"event 5"]
    box.close()
    assert box.take(5.0) is None  # a closed mailbox does not wait


def test_a_browser_that_never_acknowledges_gets_an_event_per_ack_timeout() -> None:
    box = Mailbox(ack_timeout_s=0.2)
    box.put(b"a")
    assert box.take(0.01) == b"a"
    box.put(b"b")
    started = time.monotonic()
    assert box.take(5.0) == b"b"
    assert 0.15 < time.monotonic() - started < 2.0


def test_the_field_is_sent_as_a_jpeg_with_the_overlay_drawn_in() -> None:
    data = encode_field(_frame(1_800_000_000.0))
    assert data is not None and data[:3] == b"\xff\xd8\xff"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (240, 320, 3)
    # The +-FOV/2 frame is the field's edge: red (BGR) in the first column.
    assert image[120, 0, 2] > 150 and image[120, 0, 1] < 120


class _Stream:
    """The page's event stream as the browser reads it, over a plain socket."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.sock.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        self.buffer = b""
        self.stream: int | None = None

    def events(self, timeout_s: float) -> list[dict[str, Any]]:
        """The events that arrive within timeout_s (at least one, unless none came)."""
        got: list[dict[str, Any]] = []
        self.sock.settimeout(timeout_s)
        deadline = time.monotonic() + timeout_s
        while not got and time.monotonic() < deadline:
            try:
                self.buffer += self.sock.recv(1 << 16)
            except TimeoutError:
                break
            while b"\n\n" in self.buffer:
                block, self.buffer = self.buffer.split(b"\n\n", 1)
                lines = block.split(b"\n")
                data = [line[6:] for line in lines if line.startswith(b"data: ")]
                if b"event: stream" in lines:
                    self.stream = int(data[0])
                elif data:
                    got.append(json.loads(data[0]))
        return got

    def ack(self) -> None:
        request = urllib.request.Request(
            f"http://127.0.0.1:{self.port}/ack?stream={self.stream}", method="POST")
        with urllib.request.urlopen(request, timeout=10) as answer:
            assert answer.status == 204

    def close(self) -> None:
        self.sock.close()


def _port(sink: WebSink) -> int:
    return int(sink.url.rsplit(":", 1)[1].strip("/"))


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
        with pytest.raises(urllib.error.HTTPError, match="404"):  # no such stream
            urllib.request.urlopen(urllib.request.Request(sink.url + "ack?stream=99",
                                                          method="POST"), timeout=10)
        t = time.time()
        sink.show(_frame(t))  # before any browser: kept for the first one
        browser = _Stream(_port(sink))
        try:
            first = browser.events(10)
            assert [e["seq"] for e in first] == [1] and browser.stream is not None
            assert first[0]["field"]["exposure_end_epoch_s"] == t - 0.104
            _wait_browsers(sink, 1)
            sink.show(_frame(t + 1))
            browser.ack()
            second = browser.events(10)
            assert [e["seq"] for e in second] == [2]
            assert len(second[0]["plots"]["head"]["t"]) == 50  # both frames' records
        finally:
            browser.close()
        deadline = time.monotonic() + 10
        while sink.browsers:  # the browser gone, its stream ends
            sink.show(_frame(t + 2))
            assert time.monotonic() < deadline, "the stream outlived its browser"
            time.sleep(0.05)
    finally:
        sink.close()


def test_a_slow_browser_gets_the_newest_event_and_show_never_waits_for_it() -> None:
    sink = WebSink(free_port(), prefix="fixlab")
    slow = _Stream(_port(sink))
    try:
        _wait_browsers(sink, 1)
        t = time.time()
        sink.show(_frame(t))
        assert [e["seq"] for e in slow.events(10)] == [1]
        shows_s = []
        for n in range(1, 11):  # the browser is still drawing event 1
            started = time.perf_counter()
            sink.show(_frame(t + n))
            shows_s.append(time.perf_counter() - started)
        assert max(shows_s) < 0.5, f"show waited for the browser ({max(shows_s):.2f} s)"
        assert slow.events(0.3) == []  # nothing more until it has taken in event 1
        slow.ack()
        newest = slow.events(10)
        assert [e["seq"] for e in newest] == [11]  # the newest; 2-10 dropped, not queued
        assert newest[0]["now_epoch_s"] == t + 10
    finally:
        slow.close()
        sink.close()
