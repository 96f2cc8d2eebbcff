"""services/realtime.py: the sleep that ends in a spin, locked memory, and OpenCV on one
thread."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from services.realtime import render_priority, sleep_until
from tests.conftest import REPO


def test_sleep_until_never_returns_before_its_deadline() -> None:
    for wait_s in (0.0, 0.0001, 0.0015, 0.004):
        deadline = time.monotonic() + wait_s
        sleep_until(deadline)
        assert time.monotonic() >= deadline


def test_a_deadline_already_past_returns_at_once() -> None:
    before = time.monotonic()
    sleep_until(before - 1.0)  # a second late: no sleep at all, so well under a second
    assert time.monotonic() - before < 0.5


def test_memory_is_locked_where_the_process_may_lock_it() -> None:
    # In a child: mlockall(MCL_FUTURE) would stay on for the rest of the test session.
    child = subprocess.run(
        [sys.executable, "-c", "import logging, sys\n"
         "logging.basicConfig(level=logging.INFO, stream=sys.stdout, format='%(message)s')\n"
         "from services.realtime import lock_memory\n"
         "locked = lock_memory('test', logging.getLogger())\n"
         "print(*[l for l in open('/proc/self/status') if l.startswith('VmLck')])\n"
         "sys.exit(0 if locked else 3)"],
        cwd=REPO, capture_output=True, text=True, timeout=60)
    if os.geteuid() == 0:
        assert child.returncode == 0, child.stdout + child.stderr
        assert "test: memory locked (mlockall)" in child.stdout
        locked_kb = int(child.stdout.split("VmLck:")[1].split()[0])
        assert locked_kb > 1000  # the interpreter's own pages at least
    else:  # not permitted: the plain policy, and a line that says why
        assert child.returncode in (0, 3), child.stderr
        if child.returncode == 3:
            assert "memory not locked (mlockall:" in child.stdout


def test_the_render_thread_runs_below_the_loops_and_only_when_they_are_realtime() -> None:
    assert render_priority(50) == 40
    assert render_priority(5) == 1  # still above the plain threads
    assert render_priority(0) == 0  # the plain policy, as the loops


OPENCV_THREADS = """
import os, sys
import cv2
import numpy as np
sys.path.insert(0, {repo!r})
from services.realtime import opencv_on_one_thread
if {one}:
    opencv_on_one_thread()
before = len(os.listdir("/proc/self/task"))
image = np.zeros((960, 1280), np.float32)
shift = np.eye(3)
shift[0, 2] = 0.3
for _ in range(3):
    cv2.warpPerspective(image, shift, (1280, 960))
    cv2.matchTemplate(image, image[:64, :64].copy(), cv2.TM_CCOEFF_NORMED)
print(len(os.listdir("/proc/self/task")) - before)
"""


@pytest.mark.skipif(not os.path.isdir("/proc/self/task") or (os.cpu_count() or 1) < 2,
                    reason="needs Linux's /proc and two cores (OpenCV's pool)")
def test_opencv_draws_and_matches_on_the_calling_thread() -> None:
    """The world and vision call opencv_on_one_thread: OpenCV's pool workers spun in
    sched_yield on the plain policy (the world 78 -> 60 % of a core without them)."""
    repo = str(REPO)

    def threads_added(one: bool) -> int:
        done = subprocess.run([sys.executable, "-c", OPENCV_THREADS.format(repo=repo, one=one)],
                              capture_output=True, text=True, check=True, timeout=60)
        return int(done.stdout)

    assert threads_added(False) >= 1  # (the pool this guards against exists here)
    assert threads_added(True) == 0
