"""Sessions survive every fault with their data and their counts, over a real router and a
real recorder: a client that dies, a router that is killed, a session closed by hand,
forged sequence numbers, and a full disk (a real small tmpfs)."""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import HeadRecord, SessionInfo
from services.client import alive_services, error_text, open_client, query
from services.recorder.store import read_session
from tests.conftest import ServiceProcess, StartService, fixlab

pytestmark = pytest.mark.e2e
KEYS = Keys()
IDLE_S = 2.0


@dataclass
class Lab:
    endpoint: str
    home: Path
    sessions: Path
    client: zenoh.Session
    router: ServiceProcess
    recorder: ServiceProcess
    statuses: list[SessionInfo] = field(default_factory=list)

    def start(self, name: str, extra: str = "") -> zenoh.Session | SessionInfo | str:
        answers = query(self.client, f"{KEYS.recorder_start}?name={name};experiment={{}}"
                        + extra, timeout_s=10)
        assert answers, self.recorder.log()
        if answers[0].ok is None:
            return error_text(answers[0].error)
        return decode(answers[0].ok, SessionInfo)

    def ended(self, name: str, timeout_s: float = 15.0) -> SessionInfo:
        """The recorder's word (recorder/status) that session `name` ended."""
        deadline = time.monotonic() + timeout_s
        while True:
            done = [s for s in self.statuses if s.name == name and s.state != "recording"]
            if done:
                return done[-1]
            assert time.monotonic() < deadline, self.recorder.log()
            time.sleep(0.1)

    def summary(self, name: str) -> SessionInfo:
        return msgspec.json.decode((self.sessions / f"{name}.json").read_bytes(),
                                   type=SessionInfo)


def _head_record(seq: int) -> bytes:
    return encode(HeadRecord(stamp_s=seq / 565, seq=seq, pan_deg=0.0, visual_error_deg=0.0,
                             visual_error_age_s=0.0, increment_deg=0.0, tracking=True))


class Loop:
    """Stands for the lab's loop: head records at 200 Hz from a session of its own."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_client(endpoint, timeout_s=15)
        self.publisher = self.session.declare_publisher(
            KEYS.head_record, congestion_control=zenoh.CongestionControl.BLOCK)
        self.seq = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(0.005):
            with contextlib.suppress(zenoh.ZError):  # the router is down: as the lab would
                self.publisher.put(_head_record(self.seq))
            self.seq += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.session.close()


def _open_lab(start_service: StartService, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
              endpoint: str, sessions: Path | None = None) -> Lab:
    home = tmp_path / "home"
    sessions = sessions or home / "sessions"
    monkeypatch.setenv("FIXLAB_HOME", str(home))
    monkeypatch.setenv("FIXLAB_SESSIONS_DIR", str(sessions))
    config = tmp_path / "recorder.toml"
    config.write_text(f"[recorder]\nidle_close_s = {IDLE_S}\n")
    router = start_service("router", "--listen", endpoint)
    recorder = start_service("recorder", "--connect", endpoint, "--config", str(config))
    client = open_client(endpoint, timeout_s=15)
    deadline = time.monotonic() + 20
    while "recorder" not in alive_services(client, KEYS):
        assert time.monotonic() < deadline, recorder.log()
        time.sleep(0.1)
    lab = Lab(endpoint, home, sessions, client, router, recorder)
    client.declare_subscriber(KEYS.recorder_status, lambda sample: lab.statuses.append(
        decode(sample.payload.to_bytes(), SessionInfo)))
    return lab


@pytest.fixture
def lab(start_service: StartService, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        endpoint: str) -> Iterator[Lab]:
    opened = _open_lab(start_service, tmp_path, monkeypatch, endpoint)
    yield opened
    opened.client.close()


def test_a_session_whose_client_dies_is_closed_and_the_next_run_is_not_blocked(
        lab: Lab) -> None:
    loop = Loop(lab.endpoint)  # the loop goes on: only the run's client dies
    run_client = open_client(lab.endpoint, timeout_s=15)
    try:
        refused = lab.start("no-token", ";client=run-1")
        assert isinstance(refused, str) and "recorder/client/run-1" in refused
        token = run_client.liveliness().declare_token(KEYS.recorder_client("run-1"))
        time.sleep(0.5)
        info = lab.start("held", ";client=run-1")
        assert isinstance(info, SessionInfo), info
        opened = lab.ended  # (the opening is published too)
        deadline = time.monotonic() + 5
        while not any(s.name == info.name and s.state == "recording" for s in lab.statuses):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        # An open session refuses the next one by name, and says how to close it.
        blocked = lab.start("next")
        assert isinstance(blocked, str)
        assert info.name in blocked and f"fixlab sessions --close {info.name}" in blocked
        time.sleep(IDLE_S + 1.0)  # data flows: no idle close while the client lives
        assert not any(s.name == info.name and s.state != "recording" for s in lab.statuses)
        run_client.close()  # the run's client dies (and its token with it)
        del token
        ended = opened(info.name)
        assert ended.state == "failed" and "client" in ended.reason and "went away" in ended.reason
        assert ended.message_counts[KEYS.head_record] > 100
        assert lab.summary(info.name).reason == ended.reason
        # Nothing blocks the next run now; one closed by hand says so.
        again = lab.start("by-hand")
        assert isinstance(again, SessionInfo), again
        closed = fixlab("sessions", "--connect", lab.endpoint, "--close", again.name,
                        home=lab.home)
        assert closed.returncode == 0, closed.stderr
        assert "closed by hand" in closed.stdout
        by_hand = lab.ended(again.name)
        assert (by_hand.state, by_hand.reason) == ("failed", "closed by hand")
        assert lab.summary(again.name).state == "failed"
        # Stopping a session that has ended says how it ended.
        late = query(lab.client, f"{KEYS.recorder_stop}?name={again.name};outcome=completed")
        assert late and late[0].error is not None
        assert (error_text(late[0].error)
                == f"session {again.name} already ended: failed (closed by hand)")
        twice = fixlab("sessions", "--connect", lab.endpoint, "--close", again.name,
                       home=lab.home)
        assert twice.returncode == 1 and "already ended" in twice.stderr
    finally:
        loop.close()


def test_forged_sequence_numbers_are_counted_as_resets(lab: Lab) -> None:
    loop = Loop(lab.endpoint)
    try:
        info = lab.start("forged")
        assert isinstance(info, SessionInfo), info
        time.sleep(1.0)
        forger = open_client(lab.endpoint, timeout_s=15)
        try:
            publisher = forger.declare_publisher(KEYS.head_record)
            publisher.put(_head_record(10**9))
            publisher.put(_head_record(10**9 + 50))
            time.sleep(1.0)
        finally:
            forger.close()
        answers = query(lab.client, f"{KEYS.recorder_stop}?name={info.name}")
        assert answers and answers[0].ok is not None, answers
        ended = decode(answers[0].ok, SessionInfo)
    finally:
        loop.close()
    # Two resets (into the forged numbers and back), four where a real record landed
    # between the forged pair (as under load).
    resets = ended.seq_resets.get(KEYS.head_record)
    assert resets in (2, 4), ended
    # The forged pair's own step (49) at most, not 999,995,083.
    assert ended.gaps.get(KEYS.head_record, 0) <= 49
    assert lab.summary(info.name).seq_resets == ended.seq_resets
    listed = fixlab("sessions", "--connect", lab.endpoint, home=lab.home)
    assert listed.returncode == 0
    line = next(row for row in listed.stdout.splitlines() if row.startswith(info.name))
    assert f"SEQUENCE RESETS {resets}" in line


def test_a_killed_router_leaves_no_session_open(lab: Lab) -> None:
    loop = Loop(lab.endpoint)
    try:
        info = lab.start("router-killed")
        assert isinstance(info, SessionInfo), info
        time.sleep(1.0)
        os.killpg(lab.router.proc.pid, signal.SIGKILL)
        lab.router.proc.wait()
        deadline = time.monotonic() + IDLE_S + 15
        while lab.summary(info.name).state == "recording":
            assert time.monotonic() < deadline, lab.recorder.log()
            time.sleep(0.2)
    finally:
        loop.close()
    ended = lab.summary(info.name)
    # The recorder's link to the router closed: said so (Zenoh's transport event), at once.
    assert ended.state == "failed" and "lost its link to the router at" in ended.reason
    assert ended.duration_s < 1.0 + 5  # not 55 s of nothing
    assert ended.message_counts[KEYS.head_record] > 100
    assert lab.recorder.proc.poll() is None  # the recorder goes on


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("mount") is None,
                    reason="mounting a small tmpfs (a disk that fills up) needs root")
def test_a_full_disk_fails_the_session_and_repair_changes_nothing_until_there_is_room(
        start_service: StartService, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        endpoint: str) -> None:
    disk = tmp_path / "small-disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"mount is not permitted here: {mounted.stderr.strip()}")
    try:
        filler = disk / "filler"  # the space freed later
        filler.write_bytes(os.urandom(1_200_000))
        lab = _open_lab(start_service, tmp_path, monkeypatch, endpoint, sessions=disk)
        try:
            info = lab.start("fills")
            assert isinstance(info, SessionInfo), info
            rng = np.random.default_rng(0)
            publisher = lab.client.declare_publisher(
                KEYS.target_pose, congestion_control=zenoh.CongestionControl.BLOCK)
            # 60 x 64 kB of random hex (32 kB compressed) into 0.8 MB, 25 a second: the
            # recorder's first flush (FLUSH_EVERY_S, 0.5 s) holds about 12 of them, which fit;
            # at 50 a second it held about 25, as much as the room, and the file now and then
            # kept nothing.
            for i in range(60):
                noise = rng.integers(0, 256, 32_000, dtype=np.uint8).tobytes().hex().encode()
                publisher.put(b'{"stamp_s": %d, "seq": %d, "x": "%s"}' % (i, i, noise))
                time.sleep(0.04)
            ended = lab.ended(info.name)  # the recorder ends it itself
        finally:
            lab.client.close()
        assert ended.state == "failed" and "disk full" in ended.reason, lab.recorder.log()
        on_disk = lab.summary(info.name)
        assert (on_disk.state, on_disk.reason) == ("failed", ended.reason)
        assert lab.recorder.proc.poll() is None
        path = disk / f"{info.name}.mcap"
        before = hashlib.sha256(path.read_bytes()).hexdigest()
        # Still full: repair says so and changes nothing.
        full = fixlab("repair", info.name, home=lab.home)
        assert full.returncode == 1 and "nothing was changed" in full.stderr, full.stderr
        assert sorted(p.name for p in disk.iterdir()) == sorted(
            ["filler", path.name, f"{info.name}.json"])
        assert hashlib.sha256(path.read_bytes()).hexdigest() == before
        filler.unlink()
        repaired = fixlab("repair", info.name, home=lab.home)
        assert repaired.returncode == 0, repaired.stderr
        recorded = read_session(path)  # analyze reads what repair made
        assert len(recorded.on(KEYS.target_pose)) >= 5
        after = lab.summary(info.name)
        assert after.state == "truncated" and "disk full" in after.reason
        assert after.message_counts.get(KEYS.target_pose, 0) >= 5
        assert lab.recorder.stop() == 0
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_a_recorder_that_runs_but_does_not_answer_refuses_the_run(lab: Lab) -> None:
    """A hung recorder (stopped: its liveliness token stays until its lease ends) must not
    let a run go on unrecorded in a lab that records: the run is refused, and says why."""
    from services.experiment import START_RECORDING_S, RunError, _start_recording
    from services.plans import OpenSession

    lab.recorder.proc.send_signal(signal.SIGSTOP)
    try:
        assert "recorder" in alive_services(lab.client, KEYS)
        t0 = time.monotonic()
        with pytest.raises(RunError) as refused:
            _start_recording(lab.client, KEYS, OpenSession("hung", {}), "run-hung")
        assert time.monotonic() - t0 < START_RECORDING_S + 3
        assert refused.value.refused
        assert "did not answer" in str(refused.value) and "not be recorded" in str(refused.value)
    finally:
        lab.recorder.proc.send_signal(signal.SIGCONT)
    # Awake again, it records the next run.
    info = lab.start("after")
    assert isinstance(info, SessionInfo), info


def test_a_campaign_run_is_refused_where_no_recorder_runs(
        start_service: StartService, endpoint: str) -> None:
    """A campaign's runs are measured from their sessions: without a recorder, a run is
    refused (to be resumed), not "completed" unrecorded; a single run goes on, said so."""
    from services.client import AliveWatcher
    from services.experiment import LiveEngine, RunError, _Collector
    from services.outcome import DEFAULT_LIMITS
    from services.plans import OpenSession

    start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    watcher, collector = AliveWatcher(client, KEYS), _Collector(client, KEYS)
    try:
        def engine(required: bool) -> LiveEngine:
            return LiveEngine(client, KEYS, watcher, collector, "run-x", progress=False,
                              limits=DEFAULT_LIMITS, recording_required=required)

        with pytest.raises(RunError) as refused:
            engine(True).open_session(OpenSession("campaign-run", {}))
        assert refused.value.refused and "recorder is not running" in str(refused.value)
        single = engine(False)
        single.open_session(OpenSession("single-run", {}))
        assert single.recording is None
    finally:
        collector.close()
        watcher.close()
        client.close()
