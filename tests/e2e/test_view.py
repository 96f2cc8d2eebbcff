"""`fixlab view` in a real browser: a lab, the view of it, and headless Chromium on Rerun's web
viewer. From two screenshots: the camera field is shown (not blank) and the plots move. The
screenshots stay in the test's tmp_path (their paths are printed). Then `fixlab view
--foxglove` on the same lab, connected to as Foxglove's app connects: the camera topic is a
foxglove.RawImage holding a field."""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.sessions import raw_image_data
from tests.conftest import REPO, fixlab, free_port, lab_up
from tests.e2e.browser import Browser, chromium

pytestmark = [pytest.mark.e2e,
              pytest.mark.skipif(chromium() is None, reason="no chromium (scripts/setup "
                                 "installs Debian's where it can)")]

WIDTH, HEIGHT = 1120, 720  # fewer pixels for the software rasterizer to fill
# Where the view's layout (services/view.py's blueprint) puts the camera field and the plots,
# as fractions of the page: (rows, columns).
CAMERA = ((0.13, 0.49), (0.06, 0.44))
PLOTS = ((0.07, 0.86), (0.52, 0.99))


def _region(image: np.ndarray, where: tuple[tuple[float, float], tuple[float, float]]
            ) -> np.ndarray:
    (r0, r1), (c0, c1) = where
    h, w = image.shape
    return image[int(r0 * h):int(r1 * h), int(c0 * w):int(c1 * w)]


def _gray(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("L"), dtype=np.float64)


def _camera_shown(image: np.ndarray) -> bool:
    """A mono8 field of the textured scene: mid-grey with noise and texture, not the
    viewer's flat background."""
    region = _region(image, CAMERA)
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


def _wait_http(url: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


@pytest.mark.slow  # a live lab, the Rerun viewer and Chromium: minutes
@pytest.mark.timeout(900)
def test_the_view_shows_the_live_camera_field_and_moving_plots_in_chromium(
        tmp_path: Path) -> None:
    web, grpc = free_port(), free_port()
    with lab_up(tmp_path / "home") as (home, endpoint):
        env = {**os.environ, "FIXLAB_HOME": str(home)}
        view = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "view", "--port", str(web), "--grpc-port",
             str(grpc), "--connect", endpoint, "--trace", "--duration-s", "600",
             "--field-hz", "1"],  # the default: four messages a second to the viewer
            cwd=REPO, env=env, stdout=open(tmp_path / "view.out", "wb"),  # noqa: SIM115
            stderr=open(tmp_path / "view.err", "wb"), start_new_session=True)  # noqa: SIM115
        browser = None
        try:
            _wait_http(f"http://127.0.0.1:{web}/", 90)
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
                if _camera_shown(_gray(path)):
                    first = shots[-1]
            print(f"\nscreenshots: {', '.join(str(p) for p, _ in shots)}")
            assert first is not None, f"the camera field never showed (see {shots[-1][0]})"
            time.sleep(5)
            second = browser.screenshot(tmp_path / "view-second.png"), time.time()
            print(f"screenshots compared: {first[0]} and {second[0]}")
            (tmp_path / "screenshots.json").write_text(json.dumps(
                {str(p): taken for p, taken in [*shots, second]}, indent=1))
            a, b = _gray(first[0]), _gray(second[0])
            assert _camera_shown(b), f"the camera field went blank: {second[0]}"
            changed = float(np.mean(np.abs(_region(a, PLOTS) - _region(b, PLOTS)) > 16))
            assert changed > 0.005, f"the plots did not move ({changed:.2%} of their pixels)"
            traces = [json.loads(line) for line in
                      (tmp_path / "view.out").read_text().splitlines() if line.startswith("{")]
            assert traces, "the view showed no field"
            sent_ms = [1e3 * (t["shown_epoch_s"] - t["exposure_end_epoch_s"]) for t in traces]
            print(f"view: {len(traces)} fields shown; exposure end -> sent to the viewer "
                  f"p50 {np.median(sent_ms):.0f} ms, p99 {np.percentile(sent_ms, 99):.0f} ms")
            browser.close()
            browser = None
            view.send_signal(signal.SIGTERM)
            view.wait(30)
            # The same lab over Foxglove's WebSocket protocol, as Foxglove's app connects.
            fox_port = free_port()
            fox = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "view", "--foxglove", "--port",
                 str(fox_port), "--connect", endpoint, "--duration-s", "300"], cwd=REPO,
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True)
            try:
                status, schemas, payload = _foxglove_field(fox_port, 180)
            finally:
                fox.send_signal(signal.SIGTERM)
                fox.wait(30)
            assert status.startswith("HTTP/1.1 101"), status
            assert schemas["/camera"] == "foxglove.RawImage"
            assert schemas["/head"] == "fixlab.view.Head"
            pixels = np.frombuffer(raw_image_data(payload), dtype=np.uint8)
            assert pixels.size == 320 * 240 and pixels.std() > 3  # a field, shrunk
        finally:
            if browser is not None:
                browser.close()
            for proc in (view,):
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
            for proc in (view,):
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(5)
            fixlab("down", home=home)
