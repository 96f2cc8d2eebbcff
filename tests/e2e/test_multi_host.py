"""The lab across hosts: three network namespaces stand for three machines.

- host A: the router, analysis, recorder (and the client that runs the experiment);
- host B: the world, head controller and target robot;
- host C: vision, whose link to the router runs through a relay that delays every byte by
  3 ms +- 0.5 ms each way (this kernel has no netem; tests/e2e/netdelay.py).

Each namespace has only its loopback and a veth pair to host A on a private /30: nothing
leaves the machine. A 2 Hz sinusoid (0.5 deg, Table 1's fastest kind) is run with vision
behind a 0 ms relay and then behind the 3 ms one; the loop's delay identified from each
session (T_V of the paper's G(s), fitted to the run's gain and phase against the truth)
must grow by the 6 ms the field and the visual error spend on the delayed link.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from analysis.identify import SinusoidPoint, fit_loop_delay
from protocol.config import load_config
from services.session_analysis import measure_session
from services.sessions import read_session
from tests.conftest import REPO, free_port, skip_if_timing_failed

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                       reason="network namespaces need root and iproute2's `ip`"),
]

DELAY_MS, JITTER_MS = 3.0, 0.5
HOSTS = ("a", "b", "c")
# host B and host C each reach host A over their own veth pair.
SUBNETS = {"b": "10.251.1", "c": "10.251.2"}


class Hosts:
    """The namespaces, and the processes started in them (stopped and removed on exit)."""

    def __init__(self, tag: str, home: Path) -> None:
        self.names = {host: f"fxl{tag}{host}" for host in HOSTS}
        self.home = home
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def ip(self, *args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True)

    def create(self) -> None:
        for name in self.names.values():
            self.ip("netns", "add", name)
            self.ip("-n", name, "link", "set", "lo", "up")
        a = self.names["a"]
        for host, net in SUBNETS.items():
            here, there = f"{self.names[host]}x", f"{a}{host}"
            self.ip("link", "add", here, "type", "veth", "peer", "name", there)
            self.ip("link", "set", here, "netns", self.names[host])
            self.ip("link", "set", there, "netns", a)
            self.ip("-n", a, "addr", "add", f"{net}.1/30", "dev", there)
            self.ip("-n", self.names[host], "addr", "add", f"{net}.2/30", "dev", here)
            self.ip("-n", a, "link", "set", there, "up")
            self.ip("-n", self.names[host], "link", "set", here, "up")

    def start(self, host: str, label: str, *argv: str) -> None:
        log = open(self.home / f"{label}.out", "wb")  # noqa: SIM115 (the child keeps it)
        self.procs[label] = subprocess.Popen(
            ["ip", "netns", "exec", self.names[host], sys.executable, *argv], cwd=REPO,
            env={**os.environ, "FIXLAB_HOME": str(self.home)}, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True)

    def service(self, host: str, name: str, endpoint: str, *extra: str) -> None:
        self.start(host, name, "-m", "services.cli", "service", name, "--connect", endpoint,
                   *extra)

    def run(self, host: str, *argv: str, timeout_s: float = 180
            ) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["ip", "netns", "exec", self.names[host], sys.executable, *argv],
                              cwd=REPO, env={**os.environ, "FIXLAB_HOME": str(self.home)},
                              text=True, capture_output=True, timeout=timeout_s)

    def stop(self, label: str) -> None:
        """SIGTERM to the process's whole group (it has its own session), SIGKILL after 15 s."""
        proc = self.procs.pop(label)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()

    def remove(self) -> None:
        for label in list(self.procs):
            self.stop(label)
        for name in self.names.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


@contextlib.contextmanager
def three_hosts(home: Path) -> Iterator[Hosts]:
    hosts = Hosts(str(os.getpid() % 100000), home)
    try:
        hosts.create()
        yield hosts
    finally:
        hosts.remove()


def wait_alive(hosts: Hosts, endpoint: str, services: set[str], timeout_s: float = 90) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        status = hosts.run("a", "-m", "services.cli", "status", "--connect", endpoint)
        alive = {line.split()[0] for line in status.stdout.splitlines()
                 if " alive" in line or line.rstrip().endswith("alive")}
        if services <= alive:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"not alive after {timeout_s} s: {services - alive}\n"
                                 f"{status.stdout}{status.stderr}")
        time.sleep(1)


def run_sinusoid(hosts: Hosts, endpoint: str) -> tuple[SinusoidPoint, dict[str, float]]:
    """The run's point, and the p50 latency (s) of each hop its session recorded."""
    run = hosts.run("a", "-m", "services.cli", "run", "sinusoid", "--amplitude-deg", "0.5",
                    "--period-s", "0.5", "--cycles", "16", "--quiet", "--connect", endpoint)
    skip_if_timing_failed(run)
    assert run.returncode == 0, run.stdout + run.stderr
    name = re.search(r"session (\S+) \(completed\)", run.stdout)
    assert name, run.stdout
    path = hosts.home / "sessions" / f"{name.group(1)}.mcap"
    point = measure_session(path)
    assert isinstance(point, SinusoidPoint)
    assert not point.problems, point.problems
    assert point.truth_gain is not None and point.truth_phase_deg is not None
    timing = read_session(path).timing
    assert timing is not None, "the session has no fixlab.timing record"
    hops = {}
    for hop, measured in timing.hops.items():
        assert measured.comparable and measured.latency is not None, (hop, measured)
        hops[hop] = measured.latency.p50_ms / 1000
    return point, hops


@pytest.mark.timeout(900)
def test_a_lab_on_three_hosts_measures_the_delay_added_to_visions_link(tmp_path: Path) -> None:
    home = tmp_path / "home"
    home.mkdir()
    port, relay_0, relay_delayed = free_port(), free_port(), free_port()
    with three_hosts(home) as hosts:
        hosts.start("a", "router", "-m", "services.cli", "service", "router", "--listen",
                    f"tcp/127.0.0.1:{port}", "--listen", f"tcp/10.251.1.1:{port}",
                    "--listen", f"tcp/10.251.2.1:{port}")
        router_a = f"tcp/127.0.0.1:{port}"
        for label, relay, delay in (("relay-0", relay_0, "0"),
                                    ("relay-delayed", relay_delayed, str(DELAY_MS))):
            hosts.start("a", label, "-m", "tests.e2e.netdelay", "--listen",
                        f"10.251.2.1:{relay}", "--to", f"127.0.0.1:{port}", "--delay-ms", delay,
                        "--jitter-ms", str(JITTER_MS) if delay != "0" else "0")
        time.sleep(2)  # the router listens before its clients try
        for name in ("analysis", "recorder"):
            hosts.service("a", name, router_a)
        for name in ("world", "head-controller", "target-robot"):
            hosts.service("b", name, f"tcp/10.251.1.1:{port}")
        known = load_config(None).model
        delays_s, hops = [], []
        for relay in (relay_0, relay_delayed):
            hosts.service("c", "vision", f"tcp/10.251.2.1:{relay}")
            wait_alive(hosts, router_a, {"world", "head-controller", "target-robot", "vision",
                                         "recorder", "analysis"})
            point, hop_s = run_sinusoid(hosts, router_a)
            hops.append(hop_s)
            assert point.truth_gain is not None and point.truth_phase_deg is not None
            delay_s, sigma_s = fit_loop_delay([point.freq_hz], [point.truth_gain],
                                              [point.truth_phase_deg], known)
            print(f"relay port {relay}: gain {point.truth_gain:.3f}, phase "
                  f"{point.truth_phase_deg:.1f} deg, T_V {delay_s * 1000:.2f} +- "
                  f"{sigma_s * 1000:.2f} ms; hops p50 "
                  + ", ".join(f"{k} {v * 1000:.2f} ms" for k, v in hop_s.items()))
            delays_s.append(delay_s)
            hosts.stop("vision")
    # The session's own account of its timing: both hops through vision's link got the
    # delay, the head's link to the world did not.
    for hop in ("world_to_vision", "vision_to_head"):
        grew_s = hops[1][hop] - hops[0][hop]
        assert abs(grew_s - DELAY_MS / 1000) <= 0.2 * DELAY_MS / 1000, (hop, grew_s)
    assert abs(hops[1]["head_to_world"] - hops[0]["head_to_world"]) < 0.001
    added_s = delays_s[1] - delays_s[0]
    # The field reaches vision, and the visual error the head, each DELAY_MS later.
    expected_s = 2 * DELAY_MS / 1000
    assert abs(added_s - expected_s) <= 0.2 * expected_s, (
        f"identified delay grew by {added_s * 1000:.2f} ms, expected {expected_s * 1000:.1f}")
