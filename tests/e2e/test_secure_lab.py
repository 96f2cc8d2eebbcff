"""The secure lab as real processes over a real TLS router on loopback: only the lab's own
certificates get in, and each identity may command only what the access rules give it."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
import zenoh

from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import ArcSetpoint, RecordEnvelope, SessionInfo, TruthSample
from services import security
from services.client import NoRouter, alive_services, open_client
from services.recorder.store import SessionWriter
from tests.conftest import (
    StartService,
    fixlab,
    fixlab_processes,
    free_port,
    lab_down,
    skip_if_timing_failed,
)

pytestmark = pytest.mark.e2e
KEYS = Keys()


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("certs")
    # An identity the lab CA signed but the access rules do not name.
    security.make_certs(folder, identities=(*security.IDENTITIES, "intruder"))
    return folder


@pytest.fixture
def tls_endpoint() -> str:
    return f"tls/127.0.0.1:{free_port()}"


def secure_router(start_service: StartService, endpoint: str, certs: Path) -> None:
    router = start_service("router", "--listen", endpoint, "--tls-dir", str(certs))
    deadline = time.monotonic() + 30
    while True:
        try:
            open_client(endpoint, identity=security.Identity.in_folder(certs, "admin")).close()
            return
        except NoRouter:
            assert router.proc.poll() is None, router.log()
            assert time.monotonic() < deadline, "the TLS router did not answer: " + router.log()
            time.sleep(0.2)


def as_identity(endpoint: str, certs: Path, name: str) -> zenoh.Session:
    return open_client(endpoint, timeout_s=15, identity=security.Identity.in_folder(certs, name))


def test_a_client_without_the_lab_ca_is_refused(start_service: StartService, certs: Path,
                                                tls_endpoint: str, tmp_path: Path) -> None:
    secure_router(start_service, tls_endpoint, certs)
    port = tls_endpoint.rsplit(":", 1)[1]
    other = tmp_path / "other-ca"
    security.make_certs(other, identities=["admin", "world"])

    # A certificate of another CA, even with a lab service's name, while trusting the router.
    forged = security.Identity(name="world", ca=certs / "ca.crt", cert=other / "world.crt",
                               key=other / "world.key")
    with pytest.raises(NoRouter):
        open_client(tls_endpoint, identity=forged)
    # No certificate at all (TLS, the lab CA trusted, but nothing to show).
    bare = zenoh.Config()
    bare.insert_json5("mode", '"client"')
    bare.insert_json5("connect/endpoints", json.dumps([tls_endpoint]))
    bare.insert_json5("scouting/multicast/enabled", "false")
    bare.insert_json5("transport/link/tls", json.dumps({
        "root_ca_certificate": str(certs / "ca.crt")}))
    with pytest.raises(zenoh.ZError):
        zenoh.open(bare)
    # Plain TCP on the TLS port.
    with pytest.raises(NoRouter):
        open_client(f"tcp/127.0.0.1:{port}")
    # A client that does not trust the lab CA does not talk to the router either.
    with pytest.raises(NoRouter):
        open_client(tls_endpoint, identity=security.Identity.in_folder(other, "admin"))
    # The lab's own admin certificate gets in.
    admin = as_identity(tls_endpoint, certs, "admin")
    admin.close()


class Truth:
    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.latest: TruthSample | None = None
        self.subscriber = session.declare_subscriber(KEYS.world_truth, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.latest = decode(sample.payload.to_bytes(), TruthSample)

    def target_deg(self) -> float:
        deadline = time.monotonic() + 30
        while True:
            with self.lock:
                if self.latest is not None:
                    return self.latest.target_deg
            assert time.monotonic() < deadline, "no world/truth"
            time.sleep(0.05)


def smooth_setpoints(to_deg: float, duration_s: float = 1.0) -> list[ArcSetpoint]:
    """A gentle, valid arc move at 50 Hz (well inside the arm's rates)."""
    steps = int(duration_s * 50)
    setpoints = []
    for i in range(steps + 1):
        phase = math.pi * i / steps
        setpoints.append(ArcSetpoint(
            stamp_s=i / 50, seq=i, arc_deg=to_deg * (1 - math.cos(phase)) / 2, radius_m=1.34,
            velocity_dps=to_deg * math.pi / (2 * duration_s) * math.sin(phase)))
    return setpoints


def smooth_move(session: zenoh.Session, to_deg: float, duration_s: float = 1.0) -> None:
    """The smooth move, as the target robot sends it."""
    publisher = session.declare_publisher(KEYS.world_cmd_arc)
    for setpoint in smooth_setpoints(to_deg, duration_s):
        publisher.put(encode(setpoint))
        time.sleep(0.02)
    publisher.undeclare()


def recorded_move(path: Path, to_deg: float) -> Path:
    """A session file holding the smooth move's setpoints on world/cmd/arc."""
    info = SessionInfo(name=path.stem, path=str(path), experiment={"kind": "test"},
                       started_at="2026-12-16T00:00:00Z", state="recording")
    writer = SessionWriter(path, KEYS, info)
    for setpoint in smooth_setpoints(to_deg):
        writer.write(KEYS.world_cmd_arc, encode(setpoint), RecordEnvelope(
            received_s=10 + setpoint.stamp_s, sender_stamp_s=setpoint.stamp_s,
            sender_seq=setpoint.seq))
    writer.close(msgspec.structs.replace(info, state="completed"))
    return path


def test_a_valid_certificate_without_permission_does_not_move_the_arm(
    start_service: StartService, certs: Path, tls_endpoint: str, tmp_path: Path
) -> None:
    secure_router(start_service, tls_endpoint, certs)
    world = start_service("world", "--connect", tls_endpoint, "--tls-dir", str(certs))
    admin = as_identity(tls_endpoint, certs, "admin")
    sessions = {name: as_identity(tls_endpoint, certs, name)
                for name in ("vision", "intruder", "target-robot")}
    try:
        deadline = time.monotonic() + 60
        while "world" not in alive_services(admin, KEYS):
            assert time.monotonic() < deadline and world.proc.poll() is None, world.log()
            time.sleep(0.1)
        truth = Truth(admin)
        start = truth.target_deg()
        for name in ("vision", "intruder"):  # lab certificates, no right to world/cmd/arc
            smooth_move(sessions[name], start + 2.0)
            time.sleep(0.5)
            assert truth.target_deg() == pytest.approx(start, abs=0.01), name
            assert world.proc.poll() is None
        # Nor does admin, replaying the move into the live lab even when it insists.
        home = tmp_path / "home"
        home.mkdir()
        (home / "certs").symlink_to(certs)
        replayed = fixlab("replay", str(recorded_move(tmp_path / "move.mcap", start + 2.0)),
                          "--live", "--allow-commands", "--quiet", "--connect", tls_endpoint,
                          home=home)
        assert replayed.returncode == 0 and "router drops" in replayed.stderr, replayed.stderr
        time.sleep(0.5)
        assert truth.target_deg() == pytest.approx(start, abs=0.01)
        # The one identity that may: the same commands move the arm (so the test can see it).
        smooth_move(sessions["target-robot"], start + 2.0)
        deadline = time.monotonic() + 10
        while abs(truth.target_deg() - (start + 2.0)) > 0.1:
            assert time.monotonic() < deadline, (truth.target_deg(), world.log()[-3000:])
            time.sleep(0.05)
    finally:
        for session in (*sessions.values(), admin):
            session.close()
    assert world.stop() == 0


@pytest.fixture
def secure_home(fixlab_home: Path, tls_endpoint: str) -> Iterator[Path]:
    yield fixlab_home
    lab_down(fixlab_home, tls_endpoint)  # whatever a failed test left up


@pytest.mark.slow  # a whole secure lab and a real-time run
def test_a_sinusoid_run_over_tls_with_access_control(secure_home: Path,
                                                     tls_endpoint: str) -> None:
    home = secure_home
    up = fixlab("up", "--secure", "--router-endpoint", tls_endpoint, "--timeout-s", "60",
                home=home, timeout_s=180)
    assert up.returncode == 0, up.stdout + up.stderr
    assert "mutual TLS and access control" in up.stdout
    assert (home / "certs" / "admin.key").stat().st_mode & 0o777 == 0o600
    assert json.loads((home / "lab.json").read_text())["secure"] is True
    port = tls_endpoint.rsplit(":", 1)[1]
    with pytest.raises(NoRouter):  # nothing listens in the clear
        open_client(f"tcp/127.0.0.1:{port}")

    status = fixlab("status", home=home)
    assert status.returncode == 0 and "liveliness at " + tls_endpoint in status.stdout, (
        status.stdout + status.stderr)
    bounds = fixlab("bounds", "--focal-mm", "24.5", "--freq-hz", "1", home=home)
    assert bounds.returncode == 0 and "from the running lab at " + tls_endpoint in bounds.stdout
    run = fixlab("run", "sinusoid", "--amplitude-deg", "1", "--period-s", "1", "--cycles", "3",
                 "--quiet", home=home, timeout_s=240)
    skip_if_timing_failed(run)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "completed" in run.stdout
    sessions = fixlab("sessions", home=home)
    assert "from the recorder" in sessions.stdout, sessions.stdout

    down = fixlab("down", home=home)
    assert down.returncode == 0, down.stderr
    assert fixlab_processes(tls_endpoint) == []
