"""`fixlab view` in a real browser: a lab, the view of it, and headless Chromium on Rerun's web
viewer. From two screenshots: the camera field is shown (not blank) and the plots move. The
screenshots stay in the test's tmp_path (their paths are printed)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO, fixlab, free_port, lab_up
from tests.e2e.browser import Browser, chromium

pytestmark = [pytest.mark.e2e,
              pytest.mark.skipif(chromium() is None, reason="no chromium (scripts/setup "
                                 "installs Debian's where it can)")]

WIDTH, HEIGHT = 1400, 900
# Where the view's layout (services/view.py's blueprint) puts the camera field and the plots.
CAMERA = (slice(120, 440), slice(80, 620))  # rows, columns
PLOTS = (slice(60, 780), slice(720, 1390))


def _gray(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("L"), dtype=np.float64)


def _camera_shown(image: np.ndarray) -> bool:
    """A mono8 field of the textured scene: mid-grey with noise and texture, not the
    viewer's flat background."""
    region = image[CAMERA]
    return bool(region.std() > 6.0 and 40 < region.mean() < 215)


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


@pytest.mark.timeout(600)
def test_the_view_shows_the_live_camera_field_and_moving_plots_in_chromium(
        tmp_path: Path) -> None:
    web, grpc = free_port(), free_port()
    with lab_up(tmp_path / "home") as (home, endpoint):
        env = {**os.environ, "FIXLAB_HOME": str(home)}
        view = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "view", "--port", str(web), "--grpc-port",
             str(grpc), "--connect", endpoint, "--trace", "--duration-s", "400"],
            cwd=REPO, env=env, stdout=open(tmp_path / "view.out", "wb"),  # noqa: SIM115
            stderr=open(tmp_path / "view.err", "wb"), start_new_session=True)  # noqa: SIM115
        # A motion, so that the pan moves (its outcome does not matter here).
        run = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "run", "sinusoid", "--amplitude-deg", "3",
             "--period-s", "2", "--cycles", "40"], cwd=REPO, env=env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        browser = None
        try:
            _wait_http(f"http://127.0.0.1:{web}/", 90)
            url = (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}"
                   "%2Fproxy")
            browser = Browser(width=WIDTH, height=HEIGHT)
            browser.open(url)
            shots: list[tuple[Path, float]] = []
            first = None
            deadline = time.monotonic() + 240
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
            changed = float(np.mean(np.abs(a[PLOTS] - b[PLOTS]) > 16))
            assert changed > 0.005, f"the plots did not move ({changed:.2%} of their pixels)"
            traces = [json.loads(line) for line in
                      (tmp_path / "view.out").read_text().splitlines() if line.startswith("{")]
            assert traces, "the view showed no field"
            sent_ms = [1e3 * (t["shown_epoch_s"] - t["exposure_end_epoch_s"]) for t in traces]
            print(f"view: {len(traces)} fields shown; exposure end -> sent to the viewer "
                  f"p50 {np.median(sent_ms):.0f} ms, p99 {np.percentile(sent_ms, 99):.0f} ms")
        finally:
            if browser is not None:
                browser.close()
            for proc in (run, view):
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
            for proc in (run, view):
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(5)
            fixlab("down", home=home)
