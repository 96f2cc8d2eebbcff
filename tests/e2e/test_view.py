"""`fixlab view` in a real browser: a lab with the target moving, the view of it, and headless
Chromium on the view's own page (the default). From two screenshots: the camera field is shown
(not blank) and the plots move; the page's own figure of the delay from exposure to the
browser is read off it. The screenshots stay in the test's tmp_path (their paths are printed,
with the page's text and the wall time of each in screenshots.json). Then `fixlab view
--foxglove` on the same lab, connected to as Foxglove's app connects: the camera topic is a
foxglove.RawImage holding a field. `fixlab view --rerun` (Rerun's web viewer, WebGL) has its
own, slow test: in software it takes minutes to show anything."""

from __future__ import annotations

import base64
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.sessions import raw_image_data
from tests.conftest import REPO, fixlab, free_port, lab_up
from tests.e2e.browser import Browser, chromium, wait_for_http

pytestmark = [pytest.mark.e2e,
              pytest.mark.skipif(chromium() is None, reason="no chromium (scripts/setup "
                                 "installs Debian's where it can)")]

WIDTH, HEIGHT = 1120, 720  # fewer pixels for the software rasterizer to fill
Where = tuple[tuple[float, float], tuple[float, float]]  # fractions of the page: rows, columns
# Where Rerun's layout (services/view.py's blueprint) puts the camera field and the plots.
RERUN_CAMERA: Where = ((0.13, 0.49), (0.06, 0.44))
RERUN_PLOTS: Where = ((0.07, 0.86), (0.52, 0.99))
PAGE_DELAY_LIMIT_MS = 10_000  # a live view; Rerun's viewer in software was 55-143 s behind


def _region(image: np.ndarray, where: Where) -> np.ndarray:
    (r0, r1), (c0, c1) = where
    h, w = image.shape
    return image[int(r0 * h):int(r1 * h), int(c0 * w):int(c1 * w)]


def _on_page(browser: Browser, element: str) -> Where:
    """Where an element of the page is, as fractions of the page (as the screenshot has it)."""
    box = browser.evaluate(f"(() => {{ const r = document.getElementById('{element}')"
                           ".getBoundingClientRect(); return [r.top / innerHeight, r.bottom / "
                           "innerHeight, r.left / innerWidth, r.right / innerWidth]; })()")
    return (box[0], box[1]), (box[2], box[3])


def _gray(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("L"), dtype=np.float64)


def _camera_shown(image: np.ndarray, where: Where) -> bool:
    """A mono8 field of the textured scene: mid-grey with noise and texture, not the
    viewer's flat background."""
    region = _region(image, where)
    return bool(region.std() > 6.0 and 40 < region.mean() < 215)


class _WebSocket:
    """A minimal WebSocket client (RFC 6455) for Foxglove's protocol: text and binary frames,
    masked as a client must."""

    def __init__(self, port: int, protocol: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=30)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(1.0)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket"
                           f"\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {protocol}"
                           "\r\n\r\n").encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.sock.recv(4096)
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        self.status = head.split(b"\r\n", 1)[0].decode()

    def _need(self, n: int) -> None:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("the server closed the connection")
            self.buf += chunk

    def receive(self) -> tuple[int, bytes]:
        self._need(2)
        opcode, size, at = self.buf[0] & 0x0F, self.buf[1] & 0x7F, 2
        if size in (126, 127):
            at = 4 if size == 126 else 10
            self._need(at)
            size = int.from_bytes(self.buf[2:at], "big")
        self._need(at + size)
        data, self.buf = self.buf[at:at + size], self.buf[at + size:]
        return opcode, data

    def send_text(self, text: str) -> None:
        data, mask = text.encode(), os.urandom(4)
        size = (bytes([0x80 | len(data)]) if len(data) < 126
                else bytes([0x80 | 126]) + len(data).to_bytes(2, "big"))
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        self.sock.sendall(bytes([0x81]) + size + mask + masked)


def _foxglove_field(port: int, timeout_s: float) -> tuple[str, dict[str, str], bytes]:
    """Connect as Foxglove's app does, subscribe to /camera and return the server's status
    line, the advertised topics' schemas and the first camera message's payload."""
    ws = _WebSocket(port, "foxglove.sdk.v1", timeout_s)
    channels: dict[str, tuple[int, str]] = {}
    deadline = time.monotonic() + timeout_s
    subscribed = False
    while time.monotonic() < deadline:
        opcode, data = ws.receive()
        if opcode == 1:
            message = json.loads(data)
            if message.get("op") == "advertise":
                channels.update({c["topic"]: (c["id"], c["schemaName"])
                                 for c in message["channels"]})
            if "/camera" in channels and not subscribed:
                ws.send_text(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": 7, "channelId": channels["/camera"][0]}]}))
                subscribed = True
        elif opcode == 2 and data[:1] == b"\x01" and data[1:5] == (7).to_bytes(4, "little"):
            ws.sock.close()  # MessageData: op, subscription id, log time, then the message
            return ws.status, {t: c[1] for t, c in channels.items()}, data[13:]
    raise TimeoutError(f"no camera message from Foxglove's server in {timeout_s:g} s")


def _view(args: list[str], endpoint: str, env: dict[str, str], out: Path
          ) -> subprocess.Popen[bytes]:
    with open(out.with_suffix(".out"), "wb") as stdout, \
            open(out.with_suffix(".err"), "wb") as stderr:  # the child keeps its own copies
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", "view", *args, "--connect", endpoint],
            cwd=REPO, env=env, stdout=stdout, stderr=stderr, start_new_session=True)


def _end(*procs: subprocess.Popen[bytes]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def _sent_ms(out: Path) -> list[float]:
    traces = [json.loads(line) for line in out.read_text().splitlines()
              if line.startswith("{")]
    return [1e3 * (t["shown_epoch_s"] - t["exposure_end_epoch_s"]) for t in traces]


@pytest.mark.timeout(600)
def test_the_page_shows_the_live_camera_field_and_moving_plots_in_chromium(
        tmp_path: Path) -> None:
    port = free_port()
    with lab_up(tmp_path / "home") as (home, endpoint):
        env = {**os.environ, "FIXLAB_HOME": str(home)}
        # The target moves (the plots have something to show), unrecorded.
        with open(tmp_path / "motion.err", "wb") as stderr:
            motion = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "run", "sinusoid", "--amplitude-deg",
                 "3", "--period-s", "2", "--cycles", "40", "--no-record", "--quiet",
                 "--connect", endpoint], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                stderr=stderr, start_new_session=True)
        view = _view(["--port", str(port), "--trace", "--duration-s", "500"], endpoint, env,
                     tmp_path / "view")
        browser = None
        try:
            wait_for_http(f"http://127.0.0.1:{port}/", 180)  # imports, on a loaded CPU
            browser = page = Browser(width=WIDTH, height=HEIGHT, webgl=False)
            page.open(f"http://127.0.0.1:{port}/")
            shots: list[tuple[Path, float, str]] = []

            def shot(name: str) -> tuple[Path, float, str]:
                path = page.screenshot(tmp_path / f"{name}.png")
                taken = time.time()
                text = page.evaluate("document.getElementById('clock').textContent + ' | ' + "
                                     "document.getElementById('rates').textContent")
                shots.append((path, taken, str(text)))
                return shots[-1]

            first = None
            deadline = time.monotonic() + 120
            while first is None and time.monotonic() < deadline:
                time.sleep(2)
                got = shot(f"page-wait-{len(shots)}")
                if _camera_shown(_gray(got[0]), _on_page(page, "field")):
                    first = got
            print(f"\nscreenshots: {', '.join(str(p) for p, _, _ in shots)}")
            assert first is not None, f"the camera field never showed (see {shots[-1][0]})"
            time.sleep(3)
            second = shot("page-second")
            print(f"screenshots compared: {first[0]} and {second[0]}")
            (tmp_path / "screenshots.json").write_text(json.dumps(
                [{"png": str(p), "taken_epoch_s": t, "page": text} for p, t, text in shots],
                indent=1))
            a, b = _gray(first[0]), _gray(second[0])
            assert _camera_shown(b, _on_page(page, "field")), \
                f"the camera field went blank: {second[0]}"
            plots = _on_page(page, "plots")
            changed = float(np.mean(np.abs(_region(a, plots) - _region(b, plots)) > 16))
            assert changed > 0.005, f"the plots did not move ({changed:.2%} of their pixels)"
            # The page's own figure: exposure -> this browser, when it drew the field.
            delays_ms = [float(m[1]) for _, _, text in shots[shots.index(first):]
                         if (m := re.search(r"exposure → this browser (\d+) ms", text))]
            assert delays_ms, f"the page shows no delay: {second[2]!r}"
            print(f"page: exposure -> this browser {delays_ms} ms; {second[2]}")
            # Judged once it runs (the first field drawn also waited for the page to load).
            assert delays_ms[-1] < PAGE_DELAY_LIMIT_MS, f"the page is not live: {second[2]}"
            sent_ms = _sent_ms(tmp_path / "view.out")
            assert sent_ms, "the view showed no field"
            print(f"view: {len(sent_ms)} fields shown; exposure end -> sent to the browser "
                  f"p50 {np.median(sent_ms):.0f} ms, p99 {np.percentile(sent_ms, 99):.0f} ms")
            page.close()
            browser = None
            _end(view)
            # The same lab over Foxglove's WebSocket protocol, as Foxglove's app connects.
            fox_port = free_port()
            fox = _view(["--foxglove", "--port", str(fox_port), "--duration-s", "300"],
                        endpoint, env, tmp_path / "foxglove")
            try:
                status, schemas, payload = _foxglove_field(fox_port, 180)
            finally:
                _end(fox)
            assert status.startswith("HTTP/1.1 101"), status
            assert schemas["/camera"] == "foxglove.RawImage"
            assert schemas["/head"] == "fixlab.view.Head"
            pixels = np.frombuffer(raw_image_data(payload), dtype=np.uint8)
            assert pixels.size == 320 * 240 and pixels.std() > 3  # a field, shrunk
        finally:
            if browser is not None:
                browser.close()
            _end(view, motion)
            fixlab("down", home=home)


@pytest.mark.slow  # a live lab, Rerun's viewer in software WebGL and Chromium: minutes
@pytest.mark.timeout(900)
def test_rerun_shows_the_live_camera_field_and_moving_plots_in_chromium(
        tmp_path: Path) -> None:
    web, grpc = free_port(), free_port()
    with lab_up(tmp_path / "home") as (home, endpoint):
        env = {**os.environ, "FIXLAB_HOME": str(home)}
        view = _view(["--rerun", "--port", str(web), "--grpc-port", str(grpc), "--trace",
                      "--duration-s", "600", "--field-hz", "1"], endpoint, env,
                     tmp_path / "view")
        browser = None
        try:
            wait_for_http(f"http://127.0.0.1:{web}/", 90)
            url = (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}"
                   "%2Fproxy")
            browser = Browser(width=WIDTH, height=HEIGHT)
            browser.open(url)
            shots: list[tuple[Path, float]] = []
            first = None
            deadline = time.monotonic() + 420  # a loaded CPU renders WebGL slowly
            while first is None and time.monotonic() < deadline:
                time.sleep(10)  # the viewer loads (wasm) and renders in software
                path = browser.screenshot(tmp_path / f"view-wait-{len(shots)}.png")
                shots.append((path, time.time()))
                if _camera_shown(_gray(path), RERUN_CAMERA):
                    first = shots[-1]
            print(f"\nscreenshots: {', '.join(str(p) for p, _ in shots)}")
            assert first is not None, f"the camera field never showed (see {shots[-1][0]})"
            time.sleep(5)
            second = browser.screenshot(tmp_path / "view-second.png"), time.time()
            print(f"screenshots compared: {first[0]} and {second[0]}")
            (tmp_path / "screenshots.json").write_text(json.dumps(
                {str(p): taken for p, taken in [*shots, second]}, indent=1))
            a, b = _gray(first[0]), _gray(second[0])
            assert _camera_shown(b, RERUN_CAMERA), f"the camera field went blank: {second[0]}"
            changed = float(np.mean(np.abs(_region(a, RERUN_PLOTS) - _region(b, RERUN_PLOTS))
                                    > 16))
            assert changed > 0.005, f"the plots did not move ({changed:.2%} of their pixels)"
            sent_ms = _sent_ms(tmp_path / "view.out")
            assert sent_ms, "the view showed no field"
            print(f"view: {len(sent_ms)} fields shown; exposure end -> sent to the viewer "
                  f"p50 {np.median(sent_ms):.0f} ms, p99 {np.percentile(sent_ms, 99):.0f} ms")
        finally:
            if browser is not None:
                browser.close()
            _end(view)
            fixlab("down", home=home)
