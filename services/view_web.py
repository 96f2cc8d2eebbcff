"""`fixlab view`'s own page (the default): a small HTTP server on 127.0.0.1 that serves
templates/view.html and a Server-Sent-Events stream, one JSON event per Frame (PageFeed in
services/view_core.py). The page draws the field and the plots with canvas 2D: no WebGL, so
a software-rendered browser on a CPU-only machine keeps up (Rerun's viewer, WebGL in
SwiftShader here, fell minutes behind: see the README's `fixlab view`).

Thin I/O: each browser has a Mailbox holding only the newest event not yet sent to it, so a
slow browser skips events (the page counts the gaps in `seq`) instead of queueing them, and
`show` never waits for a browser.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import jinja2

from services.view import with_overlay
from services.view_core import PLOT_WINDOW_S, Frame, PageFeed

JPEG_QUALITY = 90  # the stamp in the corner stays readable
KEEPALIVE_S = 15.0  # a comment line this often: a browser gone is noticed, proxies keep it

_ENVIRONMENT = jinja2.Environment(
    loader=jinja2.PackageLoader("services", "templates"),
    autoescape=True,  # the lab's prefix is text, never markup
    undefined=jinja2.StrictUndefined,
)


class Mailbox:
    """The newest event not yet sent to one browser. `put` replaces an event not yet taken
    (and counts it dropped): a slow browser gets the newest, never a queue, and `put` never
    waits for it."""

    def __init__(self) -> None:
        self._ready = threading.Condition()
        self._event: bytes | None = None
        self.dropped = 0
        self.closed = False

    def put(self, event: bytes) -> None:
        with self._ready:
            if self._event is not None:
                self.dropped += 1
            self._event = event
            self._ready.notify()

    def take(self, timeout_s: float) -> bytes | None:
        """The newest event, waiting up to timeout_s for one; None if none came or the
        mailbox was closed."""
        with self._ready:
            self._ready.wait_for(lambda: self._event is not None or self.closed, timeout_s)
            event, self._event = self._event, None
            return None if self.closed else event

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
        self._boxes: set[Mailbox] = set()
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
            for box in self._boxes:
                box.put(event)

    def close(self) -> None:
        with self._lock:
            for box in self._boxes:
                box.close()
        self.server.shutdown()
        self.server.server_close()

    def _subscribe(self) -> Mailbox:
        box = Mailbox()
        with self._lock:
            if self._latest is not None:
                box.put(self._latest)
            self._boxes.add(box)
        return box

    def _unsubscribe(self, box: Mailbox) -> None:
        with self._lock:
            self._boxes.discard(box)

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
                box = sink._subscribe()
                try:
                    self.wfile.write(b"retry: 1000\n\n")  # reconnect within a second
                    while True:
                        event = box.take(KEEPALIVE_S)
                        if box.closed:
                            break
                        self.wfile.write(b"data: " + event + b"\n\n" if event is not None
                                         else b": keep-alive\n\n")
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the browser went away
                finally:
                    sink._unsubscribe(box)

            def log_message(self, format: str, *args: object) -> None:
                pass  # a line per request would drown the view's own output

        return Handler
