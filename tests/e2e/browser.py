"""Headless Chromium driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`:
JSON messages ended by NUL on fds 3 and 4), so a test can open a page, wait in real time
(a page that streams data never "finishes loading") and take screenshots. Standard library
only."""

from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import select
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Any

# Software WebGL (SwiftShader through ANGLE), for a page that needs WebGL (Rerun's viewer):
# headless Chromium has no GPU here. Without it, Chromium composites in software, as a
# browser does on a machine without a GPU: with fixlab's own page open (4 frames a second),
# Chromium took 9.5 % of a core so, 49 % through SwiftShader (38 % in its GPU process).
GL_FLAGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader")
NO_GL_FLAGS = ("--disable-gpu",)


def wait_for_http(url: str, timeout_s: float) -> None:
    """Wait until `url` answers (a server that takes a while to start)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


class Browser:
    """One headless Chromium with one page."""

    def __init__(self, *, width: int = 1400, height: int = 900, webgl: bool = True) -> None:
        binary = chromium()
        if binary is None:
            raise FileNotFoundError("no chromium (Debian: apt-get install chromium)")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        # The child reads commands on fd 3 and writes answers on fd 4 (moved above 4 first,
        # so that placing one cannot overwrite the other).
        child_r = fcntl.fcntl(to_browser_r, fcntl.F_DUPFD, 10)
        child_w = fcntl.fcntl(from_browser_w, fcntl.F_DUPFD, 10)
        for fd in (to_browser_r, from_browser_w):
            os.close(fd)

        def place() -> None:
            os.dup2(child_r, 3)
            os.dup2(child_w, 4)

        self.process = subprocess.Popen(
            [binary, "--headless", "--no-sandbox", "--remote-debugging-pipe",
             f"--window-size={width},{height}", "--no-first-run", "--mute-audio",
             *(GL_FLAGS if webgl else NO_GL_FLAGS), "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            pass_fds=(3, 4), preexec_fn=place)
        os.close(child_r)
        os.close(child_w)
        self._next_id = 0
        self._buffer = b""
        self.session: str | None = None

    def call(self, method: str, params: dict[str, Any] | None = None, *,
             timeout_s: float = 60.0, page: bool = True) -> dict[str, Any]:
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method,
                                   "params": params or {}}
        if page and self.session is not None:
            message["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                answer = json.loads(raw)
                if answer.get("id") == self._next_id:
                    if "error" in answer:
                        raise RuntimeError(f"{method}: {answer['error']}")
                    result: dict[str, Any] = answer.get("result", {})
                    return result
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_browser], [], [], left)[0]:
                raise TimeoutError(f"chromium did not answer {method} in {timeout_s:g} s")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise ConnectionError("chromium closed its DevTools pipe")
            self._buffer += chunk

    def open(self, url: str) -> None:
        target = self.call("Target.createTarget", {"url": url}, page=False)["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target,
                                                           "flatten": True},
                                 page=False)["sessionId"]

    def screenshot(self, path: Path) -> Path:
        # Chromium answers once it has drawn a frame: minutes, on a loaded CPU in software.
        data = self.call("Page.captureScreenshot", {"format": "png"}, timeout_s=300)["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def evaluate(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", {"expression": expression,
                                                "returnByValue": True})
        return result.get("result", {}).get("value")

    def close(self) -> None:
        with contextlib.suppress(OSError, RuntimeError, TimeoutError, ConnectionError):
            self.call("Browser.close", page=False, timeout_s=5)
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5)
        os.close(self._to_browser)
        os.close(self._from_browser)
