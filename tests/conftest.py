"""Shared fixtures: free loopback ports, real service processes, a private FIXLAB_HOME."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest
import zenoh

from protocol.keys import Keys
from services.client import alive_services
from services.experiment import RunError, RunResult, run_experiment

REPO = Path(__file__).resolve().parents[1]


def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


# Every process the suite starts inherits this mark, so that whatever a failed teardown left
# running is found and killed when the suite ends (a lab left running starves the rest).
RUN_MARK = "FIXLAB_TEST_RUN"


def pytest_configure(config: pytest.Config) -> None:
    # A suite ended by SIGTERM (a CI time limit, `timeout`) tears its fixtures down as on
    # Ctrl-C, so that the labs they started do not outlive it.
    signal.signal(signal.SIGTERM, _interrupt)
    os.environ[RUN_MARK] = str(os.getpid())
    # The run's own cache (the world's SAPIEN probe): what an earlier run measured, under
    # another load or another version, does not decide this run's renderer.
    # (Mesa's own shader cache, content-addressed, stays where it was: compiling lavapipe's
    # shaders again costs a minute.)
    user_cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    os.environ.setdefault("MESA_SHADER_CACHE_DIR", str(user_cache))  # (Mesa adds its folder)
    cache = Path(tempfile.mkdtemp(prefix="fixlab-test-cache-"))
    os.environ["XDG_CACHE_HOME"] = str(cache)
    config.add_cleanup(lambda: shutil.rmtree(cache, ignore_errors=True))


def pytest_unconfigure(config: pytest.Config) -> None:
    left = marked_processes()
    for proc in left:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()
    if left:
        names = ", ".join(" ".join(p.info["cmdline"][-4:]) for p in left)
        print(f"\nkilled {len(left)} processes the tests left running: {names}", file=sys.stderr)


def marked_processes() -> list[psutil.Process]:
    """Processes started by this test run (they carry RUN_MARK), still running."""
    mark = os.environ.get(RUN_MARK)
    found = []
    for proc in psutil.process_iter(["cmdline"]):
        if proc.pid == os.getpid():
            continue
        with contextlib.suppress(psutil.Error):
            if proc.environ().get(RUN_MARK) == mark and proc.status() != psutil.STATUS_ZOMBIE:
                found.append(proc)
    return found


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@pytest.fixture
def endpoint() -> str:
    """A router endpoint on a free loopback port."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def fixlab_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    home = tmp_path / "fixlab-home"
    monkeypatch.setenv("FIXLAB_HOME", str(home))
    return home


class ServiceProcess:
    """A fixlab service run as a real process (`python -m services.cli service NAME ...`)."""

    def __init__(self, name: str, *args: str, log_dir: Path) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "service", name, *args],
            stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True,
        )

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, and the exit code (killed and failed if it did not exit in time)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            pytest.fail(f"{self.name} did not exit within {timeout_s} s of SIGTERM")
        finally:
            self._log.close()
        return code

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_alive(self, session: zenoh.Session, keys: Keys, timeout_s: float) -> None:
        """Wait for this service's liveliness token (its log in the failure)."""
        deadline = time.monotonic() + timeout_s
        while self.name not in alive_services(session, keys):
            assert time.monotonic() < deadline, self.log()
            time.sleep(0.05)


StartService = Callable[..., ServiceProcess]


@contextlib.contextmanager
def _services_in(log_dir: Path) -> Iterator[StartService]:
    started: list[ServiceProcess] = []

    def start(name: str, *args: str) -> ServiceProcess:
        service = ServiceProcess(name, *args, log_dir=log_dir)
        started.append(service)
        return service

    try:
        yield start
    finally:
        for service in reversed(started):
            if service.proc.poll() is None:
                os.killpg(service.proc.pid, signal.SIGKILL)
                service.proc.wait()


@pytest.fixture
def start_service(tmp_path: Path) -> Iterator[StartService]:
    """Start services as real processes; whatever a test leaves running is killed after it."""
    with _services_in(tmp_path) as start:
        yield start


@pytest.fixture(scope="module")
def start_module_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[StartService]:
    """start_service for services shared by a module's tests (killed after the module)."""
    with _services_in(tmp_path_factory.mktemp("services")) as start:
        yield start


@pytest.fixture(scope="module")
def module_endpoint() -> str:
    """A router endpoint on a free loopback port, for a module's shared services."""
    return f"tcp/127.0.0.1:{free_port()}"


def fixlab(*args: str, home: Path, timeout_s: float = 90) -> subprocess.CompletedProcess[str]:
    """The `fixlab` command, as a user runs it, with its own FIXLAB_HOME."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO,
                          env={**os.environ, "FIXLAB_HOME": str(home)}, text=True,
                          capture_output=True, timeout=timeout_s)


@contextlib.contextmanager
def lab_up(home: Path) -> Iterator[tuple[Path, str]]:
    """The whole lab (`fixlab up` on a free port) in `home`, down again after: (home, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        up = fixlab("up", "--router-endpoint", endpoint, home=home)
        assert up.returncode == 0, up.stdout + up.stderr
        yield home, endpoint
    finally:  # also when `up` failed or timed out: what it started is stopped
        lab_down(home, endpoint)


def lab_down(home: Path, endpoint: str) -> None:
    """`fixlab down`, then kill whatever of the lab at `endpoint` is still running (also when
    `down` failed or timed out)."""
    try:
        fixlab("down", home=home)
    finally:
        for proc in fixlab_processes(endpoint):
            with contextlib.suppress(psutil.NoSuchProcess):
                proc.kill()


@pytest.fixture(scope="module")
def running_lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    """The whole lab, shared by one test module: (home, endpoint)."""
    with lab_up(tmp_path_factory.mktemp("lab")) as running:
        yield running


def fixlab_processes(endpoint: str) -> list[psutil.Process]:
    """fixlab service processes still running on this machine for the lab at `endpoint`."""
    port = endpoint.rsplit(":", 1)[1]
    found = []
    for proc in psutil.process_iter(["cmdline"]):
        cmdline = proc.info["cmdline"] or []
        if "services.cli" in cmdline and any(arg.endswith(f":{port}") for arg in cmdline):
            found.append(proc)
    return found


# A live run that ends failed only because the world did not hold real time measured nothing:
# on a machine too slow or too loaded for the lab, the tests that need a valid measurement
# are skipped with the world's own account, never passed on a wrong one.
SLOW_MACHINE = "this machine did not hold the lab's real time"


def live_run(session: zenoh.Session, keys: Keys, params: dict[str, str], **kwargs: Any
             ) -> RunResult:
    """services.experiment.run_experiment, skipping the test when the run failed only on
    the world's timing (the RunError's problems are all of kind "timing")."""
    try:
        return run_experiment(session, keys, params, **kwargs)
    except RunError as exc:
        if exc.problems and all(p.kind == "timing" for p in exc.problems):
            pytest.skip(f"{SLOW_MACHINE}: {exc}")
        raise


def skip_if_timing_failed(run: subprocess.CompletedProcess[str]) -> None:
    """The same for `fixlab run` as a command: it names the kinds of checks that failed."""
    if run.returncode == 1 and "fixlab run: failed checks: timing\n" in run.stderr:
        reason = next(line for line in run.stderr.splitlines() if "FAILED" in line)
        pytest.skip(f"{SLOW_MACHINE}: {reason}")
