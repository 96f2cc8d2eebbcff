"""`fixlab view`'s own page (the default): a small HTTP server on 127.0.0.1 that serves
templates/view.html and a Server-Sent-Events stream, one JSON event per Frame (PageFeed in
services/view_core.py). The page draws the field and the plots with canvas 2D: no WebGL, so
a software-rendered browser on a CPU-only machine keeps up (Rerun's viewer, WebGL in
SwiftShader here, fell minutes behind: see the README's `fixlab view`).

Thin I/O: each browser's stream has a Mailbox holding only the newest event not yet sent to
it, and sends the next only when the page has acknowledged the last (POST /ack, once drawn),
so a slow browser skips events (the page counts the gaps in `seq`) instead of queueing them
in the sockets or in itself, and `show` never waits for a browser.
"""

from __future__ import annotations

import itertools
import json
import select
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import jinja2

from services.view import with_overlay
from services.view_core import PLOT_WINDOW_S, Frame, PageFeed

JPEG_QUALITY = 90  # the stamp in the corner stays readable
KEEPALIVE_S = 15.0  # a comment line after this long quiet: proxies keep the stream open
GONE_CHECK_S = 1.0  # how often a quiet stream checks whether its browser has gone

_ENVIRONMENT = jinja2.Environment(
    loader=jinja2.PackageLoader("services", "templates"),
    autoescape=True,  # the lab's prefix is text, never markup
    undefined=jinja2.StrictUndefined,
)


class Mailbox:
    """The newest event not yet sent to one browser. `put` replaces an event not yet taken
    (and counts it dropped), and never waits. `take` hands out the next one only once the
    browser has acknowledged the last (`ack`, after it drew it) or ack_timeout_s has passed:
    what a slow browser has not taken in waits here, where a newer event replaces it, rather
    than in the sockets' and the browser's buffers, where it would queue."""

    def __init__(self, ack_timeout_s: float = 10.0) -> None:
        self.ack_timeout_s = ack_timeout_s
        self._ready = threading.Condition()
        self._event: bytes | None = None
        self._unacked_since: float | None = None  # monotonic: when the last was sent
        self.dropped = 0
        self.closed = False

    def put(self, event: bytes) -> None:
        with self._ready:
            if self._event is not None:
                self.dropped += 1
            self._event = event
            self._ready.notify()

    def ack(self) -> None:
        with self._ready:
            self._unacked_since = None
            self._ready.notify()

    def take(self, timeout_s: float) -> bytes | None:
        """The newest event, once there is one and the browser is ready for it, waiting up
        to timeout_s; None if none was due by then or the mailbox was closed."""
        deadline = time.monotonic() + timeout_s
        with self._ready:
            while not self.closed:
                now = time.monotonic()
                waited = None if self._unacked_since is None else now - self._unacked_since
                if self._event is not None and (waited is None
                                                or waited >= self.ack_timeout_s):
                    event, self._event = self._event, None
                    self._unacked_since = now
                    return event
                left = deadline - now
                if left <= 0:
                    return None
                if waited is not None:
                    left = min(left, self.ack_timeout_s - waited)
                self._ready.wait(left)
            return None

    def close(self) -> None:
        with self._ready:
            self.closed = True
            self._ready.notify_all()


def encode_field(frame: Frame) -> bytes | None:
    """The frame's field as JPEG, the overlay drawn in (None without a field)."""
    if frame.field_image is None:
        return None
    bgr = with_overlay(frame.field_image, frame.overlay)[:, :, ::-1]  # cv2 writes BGR
    ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return data.tobytes() if ok else None


class WebSink:
    """The page at http://127.0.0.1:PORT/ and its event stream at /events."""

    def __init__(self, port: int, *, prefix: str, window_s: float = PLOT_WINDOW_S) -> None:
        self.feed = PageFeed(window_s)
        self.page = _ENVIRONMENT.get_template("view.html").render(
            prefix=prefix, window_s=window_s).encode()
        self._lock = threading.Lock()
        self._boxes: dict[int, Mailbox] = {}  # by stream id
        self._ids = itertools.count(1)
        self._latest: bytes | None = None  # for a browser that connects between events
        self.server = ThreadingHTTPServer(("127.0.0.1", port), self._handler())
        self.server.daemon_threads = True  # a browser's stream never holds the exit
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/"
        self._thread = threading.Thread(target=self.server.serve_forever, name="view-web",
                                        daemon=True)
        self._thread.start()

    @property
    def browsers(self) -> int:
        with self._lock:
            return len(self._boxes)

    def show(self, frame: Frame) -> None:
        event = json.dumps(self.feed.event(frame, encode_field(frame)),
                           separators=(",", ":")).encode()
        with self._lock:
            self._latest = event
            for box in self._boxes.values():
                box.put(event)

    def close(self) -> None:
        with self._lock:
            for box in self._boxes.values():
                box.close()
        self.server.shutdown()
        self.server.server_close()

    def _subscribe(self) -> tuple[int, Mailbox]:
        box = Mailbox()
        with self._lock:
            if self._latest is not None:
                box.put(self._latest)
            stream = next(self._ids)
            self._boxes[stream] = box
        return stream, box

    def _unsubscribe(self, stream: int) -> None:
        with self._lock:
            self._boxes.pop(stream, None)

    def _ack(self, stream: int) -> bool:
        with self._lock:
            box = self._boxes.get(stream)
        if box is not None:
            box.ack()
        return box is not None

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        sink = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                if path == "/":
                    self._send(200, "text/html; charset=utf-8", sink.page)
                elif path == "/events":
                    self._stream()
                else:
                    self._send(404, "text/plain; charset=utf-8", b"not found\n")

            def do_POST(self) -> None:
                path, _, query = self.path.partition("?")
                stream = query.removeprefix("stream=")
                if path == "/ack" and stream.isdigit() and sink._ack(int(stream)):
                    self._send(204, "text/plain; charset=utf-8", b"")
                else:
                    self._send(404, "text/plain; charset=utf-8", b"no such stream\n")

            def _send(self, code: int, kind: str, body: bytes) -> None:
                self.send_response(code)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def _stream(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                stream, box = sink._subscribe()
                try:
                    # Reconnect within a second; the stream's id, for the page's acks.
                    self.wfile.write(b"retry: 1000\nevent: stream\ndata: %d\n\n" % stream)
                    quiet_since = time.monotonic()
                    while True:
                        event = box.take(GONE_CHECK_S)
                        if box.closed or (event is None and self._gone()):
                            break
                        if event is not None:
                            self.wfile.write(b"data: " + event + b"\n\n")
                        elif time.monotonic() - quiet_since > KEEPALIVE_S:
                            self.wfile.write(b": keep-alive\n\n")
                        else:
                            continue
                        quiet_since = time.monotonic()
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the browser went away
                finally:
                    sink._unsubscribe(stream)

            def _gone(self) -> bool:
                """The browser closed its end (its stream reads as ended)."""
                if not select.select([self.connection], [], [], 0)[0]:
                    return False
                try:
                    peeked: bytes = self.connection.recv(1, socket.MSG_PEEK)
                except OSError:
                    return True
                return peeked == b""

            def log_message(self, format: str, *args: object) -> None:
                pass  # a line per request would drown the view's own output

        return Handler
