"""What watching the lab costs and how live it is (issue 19): the head loop's period over
--seconds of its record with no view, then as long again with `fixlab view` open in headless
Chromium (the page by default, `--rerun` for Rerun's viewer); and the delay from a field's
exposure to the browser drawing it, as the page itself measures it (its `drawnDelayS`, shown
on screen), read once a second. Keeps the last screenshot in --out. Prints figures; asserts
nothing.

    .venv/bin/python bench/bench_view.py [--seconds 60] [--field-hz 1] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.lab import fixlab, free_endpoint, free_port, head_periods  # noqa: E402
from protocol.codec import decode  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from protocol.messages import HeadRecord  # noqa: E402
from services.client import open_client, query  # noqa: E402
from tests.e2e.browser import Browser, wait_for_http  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="each phase's length (without, then with the view), in s")
    parser.add_argument("--field-hz", type=float, default=None,
                        help="the view's fields a second (default: the view's own)")
    parser.add_argument("--out", type=Path, default=Path("bench-view"),
                        help="where the last screenshot goes")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    endpoint, port = free_endpoint(), free_port()
    keys = Keys()
    with tempfile.TemporaryDirectory() as home:
        fixlab("up", "--router-endpoint", endpoint, home=home)
        session = open_client(endpoint)
        lock = threading.Lock()
        stamps: list[float] = []

        def on_record(sample: object) -> None:
            m = decode(sample.payload.to_bytes(), HeadRecord)  # type: ignore[attr-defined]
            with lock:
                stamps.append(m.stamp_s)

        subscriber = session.declare_subscriber(keys.head_record, on_record)
        view: subprocess.Popen[bytes] | None = None
        browser: Browser | None = None
        try:
            cycles = int(2 * args.seconds / 5) + 6  # a 5 deg / 5 s sinusoid through both
            answers = query(session, keys.target_motion + "?kind=sinusoid;amplitude_deg=5;"
                            f"period_s=5;cycles={cycles}", timeout_s=5)
            if not (answers and answers[0].ok):
                raise SystemExit(f"the target robot refused the motion: {answers}")
            time.sleep(2.0)  # past the move to the motion's start
            with lock:
                stamps.clear()
            time.sleep(args.seconds)
            with lock:
                without, stamps[:] = list(stamps), []
            rate = () if args.field_hz is None else ("--field-hz", str(args.field_hz))
            view = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "view", "--port", str(port), *rate],
                cwd=REPO, env={**os.environ, "FIXLAB_HOME": home},
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            url = f"http://127.0.0.1:{port}/"
            wait_for_http(url, 30.0)
            browser = Browser(webgl=False)  # (software compositing, as without a GPU)
            browser.open(url)
            time.sleep(5.0)  # the page's first fields
            with lock:
                stamps.clear()
            delays_s: list[float] = []
            began = time.monotonic()
            while time.monotonic() - began < args.seconds:
                time.sleep(1.0)
                value = browser.evaluate("typeof drawnDelayS === 'number' ? drawnDelayS : null")
                if isinstance(value, (int, float)) and value > 0:
                    delays_s.append(float(value))
            with lock:
                with_view = list(stamps)
            shot = browser.screenshot(args.out / "view.png")
        finally:
            if browser is not None:
                browser.close()
            if view is not None:
                view.terminate()
                view.wait(10)
            subscriber.undeclare()
            session.close()
            fixlab("down", home=home, check=False)
    print(f"head loop, {args.seconds:g} s without the view: " + head_periods(without))
    print(f"head loop, {args.seconds:g} s with the view open in headless Chromium: "
          + head_periods(with_view))
    if delays_s:
        ms = np.asarray(delays_s) * 1e3
        print(f"exposure -> browser, as the page measures it, {len(ms)} readings (1 a second): "
              f"p50 {np.median(ms):.0f} ms, p99 {np.percentile(ms, 99):.0f} ms, max "
              f"{ms.max():.0f} ms")
    else:
        print("exposure -> browser: the page drew no field")
    print(f"screenshot: {shot}; load average now {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
