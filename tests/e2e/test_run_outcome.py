"""A run's outcome is the truth: `fixlab run` against a real lab ends failed (exit 1, the
reason on the first line, the session marked failed) when the loop did not do what the run
claims, and refuses (exit 2) a run that could not measure anything.

Each fault is made for real: the world process stopped with SIGSTOP (its physics stalls and
slips), a foreign client closing the session mid-run, the recorder killed, the router
killed, a vision server that can find nothing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from protocol.keys import Keys
from services import lab
from services.client import AliveWatcher, alive_services, open_client, query
from tests.conftest import (
    REPO,
    StartService,
    fixlab,
    fixlab_processes,
    free_port,
    lab_up,
    skip_if_timing_failed,
)

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(240)]
RUN = ("run", "sinusoid", "--amplitude-deg", "1", "--period-s", "1", "--cycles", "3",
       "--quiet")


def service_pid(home: Path, name: str) -> int:
    state = lab.LabState.load(home)
    assert state is not None
    return next(s.pid for s in state.services if s.name == name)


def start_run(home: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "services.cli", *RUN], cwd=REPO,
                            env={**os.environ, "FIXLAB_HOME": str(home)}, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


class Fault:
    """`action()`, `seconds` after the motion starts (the robot's motion status), in a thread;
    `done()` says it happened (a fault that never came tests nothing)."""

    def __init__(self, home: Path, seconds: float, action: Callable[[], None]) -> None:
        from protocol.codec import decode
        from protocol.messages import MotionStatus

        state = lab.LabState.load(home)
        assert state is not None
        self._began, self._acted = threading.Event(), threading.Event()
        self._client = open_client(state.router_endpoint, timeout_s=15)
        self._subscriber = self._client.declare_subscriber(
            Keys().target_status, lambda s: self._began.set() if (
                decode(s.payload.to_bytes(), MotionStatus).state == "started") else None)
        # A round trip through the router after the declaration: the subscription is in
        # place there before the run starts (else a loaded machine misses the start).
        alive_services(self._client, Keys())
        self._seconds, self._action = seconds, action
        self._thread = threading.Thread(target=self._later, daemon=True)
        self._thread.start()

    def _later(self) -> None:
        try:
            if self._began.wait(90):
                time.sleep(self._seconds)
                self._action()
                self._acted.set()
        finally:
            self._subscriber.undeclare()
            self._client.close()

    def done(self) -> bool:
        self._thread.join(10)
        return self._acted.is_set()


def finished(run: subprocess.Popen[str], timeout_s: float = 120) -> tuple[int, str, str]:
    out, err = run.communicate(timeout=timeout_s)
    return run.returncode, out, err


def sessions(home: Path) -> list[dict[str, object]]:
    listed = fixlab("sessions", "--json", home=home)
    assert listed.returncode == 0, listed.stderr
    found: list[dict[str, object]] = json.loads(listed.stdout)
    return found


# First in the module: this test starts services of its own, and runs before the shared
# lab (running_lab) is up, so that a second world does not take half the CPU theirs need.
def test_a_camera_that_sees_no_target_refuses_the_run(tmp_path: Path, endpoint: str,
                                                      start_service: StartService) -> None:
    # A vision server that finds nothing stands for the issue's untextured plate ("camera
    # gain 0.000, target lost YES, 0.00 s ... (completed)").
    blind = tmp_path / "blind.toml"
    blind.write_text("[vision]\nscore_threshold = 0.999\n")
    start_service("router", "--listen", endpoint)
    for name in ("world", "target-robot", "head-controller"):
        start_service(name, "--connect", endpoint)
    start_service("vision", "--connect", endpoint, "--config", str(blind))
    client = open_client(endpoint, timeout_s=60)  # services take seconds to import
    watcher = AliveWatcher(client, Keys())
    try:
        missing = watcher.wait_for({"world", "target-robot", "head-controller", "vision"}, 60)
        assert not missing, f"did not come up: {', '.join(sorted(missing))}"
    finally:
        watcher.close()
        client.close()
    run = subprocess.run([sys.executable, "-m", "services.cli", *RUN, "--connect", endpoint,
                          "--no-record"], cwd=REPO, text=True, capture_output=True,
                         timeout=120, env={**os.environ, "FIXLAB_HOME": str(tmp_path / "h")})
    assert run.returncode == 2, run.stdout + run.stderr
    assert "the target is not in view" in run.stderr.splitlines()[0], run.stderr


def test_a_good_run_completes(running_lab: tuple[Path, str]) -> None:
    home, _ = running_lab
    code, out, err = finished(start_run(home))
    skip_if_timing_failed(subprocess.CompletedProcess(RUN, code, out, err))
    assert code == 0, err
    assert "(completed)" in out and "FAILED" not in err


# The motion begins after 1.5 s of positioning: a stall from 1.3 to 1.7 s straddles its
# start (the status the world sends on resuming already holds the slip), one at 2.5 s is a
# second into it.
@pytest.mark.parametrize("stall_at_s", [1.3, 2.5], ids=["straddling-the-start", "mid-motion"])
def test_a_world_that_stalls_fails_the_run(running_lab: tuple[Path, str], stall_at_s: float
                                           ) -> None:
    home, _ = running_lab
    world = service_pid(home, "world")

    def stall() -> None:
        os.kill(world, signal.SIGSTOP)
        time.sleep(0.4)
        os.kill(world, signal.SIGCONT)

    fault = Fault(home, stall_at_s, stall)
    code, out, err = finished(start_run(home))
    assert fault.done(), "the fault was never made: " + out + err
    assert code == 1, out + err
    first = err.strip().splitlines()[0]
    # (a machine that cannot hold the field rate fails the run on its dropped fields too)
    assert first.startswith("fixlab run: FAILED:"), err
    assert any(why in first for why in ("behind real time", "slipped", "camera fields")), err
    assert "fixlab run: failed checks: timing" in err
    assert "not a valid result" in out
    newest = sessions(home)[-1]
    assert newest["state"] == "failed" and "the world" in str(newest["reason"])


def test_a_foreign_stop_of_the_recording_fails_the_run(running_lab: tuple[Path, str]) -> None:
    home, endpoint = running_lab

    def foreign_stop() -> None:
        client = open_client(endpoint)
        try:
            query(client, f"{Keys().recorder_stop}?outcome=completed", timeout_s=5)
        finally:
            client.close()

    fault = Fault(home, 1.0, foreign_stop)
    code, out, err = finished(start_run(home))
    assert fault.done(), "the fault was never made: " + out + err
    assert code == 1, out + err
    first = err.splitlines()[0]
    assert first.startswith("fixlab run: FAILED:"), err
    assert "the recording ended before the run did" in first and "closed completed" in first


def test_a_killed_recorder_fails_the_run(running_lab: tuple[Path, str]) -> None:
    home, _ = running_lab
    recorder = service_pid(home, "recorder")
    fault = Fault(home, 1.0, lambda: os.kill(recorder, signal.SIGKILL))
    code, out, err = finished(start_run(home))
    assert fault.done(), "the fault was never made: " + out + err
    assert code == 1, out + err
    assert "the recorder stopped during the run" in err.splitlines()[0], err
    up = fixlab("up", home=home)  # the rest of the module's lab needs its recorder back
    assert up.returncode == 0, up.stdout + up.stderr


@pytest.fixture
def own_lab(tmp_path: Path) -> Iterator[tuple[Path, str]]:
    """A lab of the test's own, for faults that take the whole lab down."""
    with lab_up(tmp_path / "lab") as running:
        yield running


@pytest.mark.slow  # a lab of its own, taken down: minutes
def test_a_killed_router_is_named_and_fails_the_run_quickly(own_lab: tuple[Path, str]
                                                            ) -> None:
    home, _ = own_lab
    router = service_pid(home, "router")
    fault = Fault(home, 1.0, lambda: os.kill(router, signal.SIGKILL))
    began = time.monotonic()
    code, out, err = finished(start_run(home))
    assert fault.done(), "the fault was never made: " + out + err
    assert code == 1, out + err
    first = err.splitlines()[0]
    assert "the router went away" in first, err
    assert "head-controller" not in first  # the router is named, not the services
    assert time.monotonic() - began < 60


@pytest.mark.slow  # every camera field recorded: more than a slow machine's recorder keeps up with
def test_a_full_disk_fails_the_run_with_the_reason(tmp_path: Path) -> None:
    # The sessions folder on a real 3 MB tmpfs, and every camera field recorded: the disk
    # fills within seconds of the motion.
    home = tmp_path / "lab"
    sessions_dir = home / "sessions"
    sessions_dir.mkdir(parents=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs",
                              str(sessions_dir)], capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        up = fixlab("up", "--router-endpoint", endpoint, home=home)
        assert up.returncode == 0, up.stdout + up.stderr
        run = fixlab(*RUN, "--frames", "all", home=home, timeout_s=120)
        assert run.returncode == 1, run.stdout + run.stderr
        first = run.stderr.splitlines()[0]
        assert first.startswith("fixlab run: FAILED:"), run.stderr
        assert "the recording ended before the run did" in first, run.stderr
        assert "closed failed" in first and "disk" in first.lower(), run.stderr
    finally:
        fixlab("down", home=home)
        for proc in fixlab_processes(endpoint):
            proc.kill()
        subprocess.run(["umount", "-l", str(sessions_dir)], check=False)
