"""Recording sessions of real runs over a real router, reading them back with the mcap
library alone, replaying them, and surviving a killed recorder and a full disk."""

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from protocol.codec import decode
from protocol.config import ServiceConfig
from protocol.keys import REPLAY_PREFIX, Keys
from protocol.messages import SessionInfo
from services import lab
from services.client import alive_services, error_text, open_client, query
from services.realtime import transport_priority
from services.sessions import CONFIG_METADATA, ENVELOPE_PREFIX, RAW_IMAGE_SCHEMA, read_session
from tests.conftest import StartService, fixlab, free_port, live_run

pytestmark = pytest.mark.e2e
KEYS = Keys()


@pytest.fixture(scope="module")
def recorded_run(running_lab: tuple[Path, str]) -> tuple[SessionInfo, Path]:
    _home, endpoint = running_lab
    session = open_client(endpoint)
    try:
        result = live_run(session, KEYS, {"kind": "sinusoid", "amplitude_deg": "1.0",
                                                "period_s": "1.0", "cycles": "2"},
                                focal_mm=24.5, progress=False, frames=10)
    finally:
        session.close()
    assert result.session is not None
    return result.session, Path(result.session.path)


def test_a_run_is_recorded_losslessly(recorded_run: tuple[SessionInfo, Path],
                                      running_lab: tuple[Path, str]) -> None:
    info, path = recorded_run
    assert info.state == "completed" and info.gaps == {}
    assert path.parent == running_lab[0] / "sessions"
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        sequences: dict[str, list[int]] = {}
        for _, channel, message in reader.iter_messages():
            if not channel.topic.startswith(ENVELOPE_PREFIX):
                sequences.setdefault(channel.topic, []).append(message.sequence)
        for channel in summary.channels.values():
            if channel.topic.startswith(ENVELOPE_PREFIX):
                continue
            if channel.message_encoding == "json":
                schema = summary.schemas[channel.schema_id]
                assert schema.encoding == "jsonschema", channel.topic
                json.loads(schema.data)
            else:
                assert channel.topic == KEYS.world_field
                assert channel.message_encoding == "protobuf"
                assert summary.schemas[channel.schema_id].name == RAW_IMAGE_SCHEMA
        metadata = {m.name for m in reader.iter_metadata()}
    for key in (KEYS.world_encoder, KEYS.world_truth, KEYS.head_record, KEYS.vision_error,
                KEYS.target_pose, KEYS.world_cmd_pan, KEYS.world_cmd_arc):
        seqs = sequences[key]
        # Every message each publisher numbered between the first and the last is there.
        assert len(seqs) == max(seqs) - min(seqs) + 1 == info.message_counts[key], key
        assert seqs == sorted(seqs), key
    from services.recorder.store import read_session

    recorded = read_session(path)
    truth = recorded.on(KEYS.world_truth)
    assert all(m.envelope.hlc for m in truth)  # Zenoh's HLC timestamp, from the router
    assert all(m.envelope.sender_seq is not None for m in truth)
    fields = sequences[KEYS.world_field]
    assert fields and all(seq % 10 == 0 for seq in fields)
    services = ("world", "vision", "head-controller", "target-robot", "analysis", "recorder",
                "router")
    assert {f"fixlab.config.{s}" for s in services} <= metadata
    assert {"fixlab.session", "fixlab.outcome"} <= metadata


def test_sessions_are_listed_over_zenoh_and_analyzed_offline(
        recorded_run: tuple[SessionInfo, Path], running_lab: tuple[Path, str]) -> None:
    info, _ = recorded_run
    home, endpoint = running_lab
    session = open_client(endpoint)
    try:
        answers = query(session, KEYS.recorder_sessions)
    finally:
        session.close()
    assert answers and answers[0].ok is not None
    listed = {s.name: s for s in msgspec.json.decode(answers[0].ok, type=list[SessionInfo])}
    assert listed[info.name].state == "completed"
    analyzed = fixlab("analyze", info.name, home=home)
    assert analyzed.returncode == 0, analyzed.stderr
    assert "camera gain against the target" in analyzed.stdout
    missing = fixlab("analyze", "no-such-session", home=home)
    assert missing.returncode == 1 and "no session 'no-such-session'" in missing.stderr


def test_replay_delivers_the_same_bytes_in_order_with_the_recorded_timing(
        recorded_run: tuple[SessionInfo, Path], running_lab: tuple[Path, str]) -> None:
    info, path = recorded_run
    home, endpoint = running_lab
    topics = ("target/pose", "head/record", "vision/error")
    replay_keys = Keys(REPLAY_PREFIX)
    got: dict[str, list[tuple[bytes, float]]] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.setdefault(str(sample.key_expr), []).append(
                (sample.payload.to_bytes(), time.monotonic()))

    session = open_client(endpoint)
    subscriber = session.declare_subscriber(f"{REPLAY_PREFIX}/**", on_sample)
    try:
        time.sleep(0.3)
        replayed = fixlab("replay", info.name, "--topics", *topics, "--quiet", home=home)
        assert replayed.returncode == 0, replayed.stderr
        time.sleep(0.3)
    finally:
        subscriber.undeclare()
        session.close()
    from services.recorder.store import read_session

    recorded = read_session(path)
    for topic in topics:
        sent = recorded.on(f"fixlab/{topic}")
        arrived = got[f"{REPLAY_PREFIX}/{topic}"]
        assert [m.payload for m in sent] == [payload for payload, _ in arrived], topic
    assert not any(key.startswith("fixlab/") for key in got)  # the live lab saw nothing
    poses = recorded.on(KEYS.target_pose)
    recorded_t = np.array([m.log_time_ns for m in poses]) / 1e9
    arrived_t = np.array([t for _, t in got[replay_keys.target_pose]])
    span_recorded = recorded_t[-1] - recorded_t[0]
    span_replayed = arrived_t[-1] - arrived_t[0]
    assert span_replayed == pytest.approx(span_recorded, rel=0.05)
    intervals = np.diff(arrived_t) - np.diff(recorded_t)
    assert np.median(np.abs(intervals)) < 0.05 * np.median(np.diff(recorded_t))
    fast = fixlab("replay", info.name, "--speed", "0", "--quiet", home=home)
    assert fast.returncode == 0
    assert "recorded in" in fast.stdout


@pytest.mark.slow  # a lab of its own and a real-time run
def test_a_sigkilled_recorder_leaves_a_file_repair_makes_readable(
        running_lab: tuple[Path, str]) -> None:
    home, endpoint = running_lab
    session = open_client(endpoint)
    try:
        answers = query(session, KEYS.recorder_start + "?name=killed;experiment={}")
        assert answers and answers[0].ok is not None
        info = decode(answers[0].ok, SessionInfo)
        time.sleep(3.0)
        state = lab.LabState.load(home)
        assert state is not None
        recorder = next(s for s in state.services if s.name == "recorder")
        os.kill(recorder.pid, signal.SIGKILL)
        deadline = time.monotonic() + 5
        while "recorder" in alive_services(session, KEYS):
            assert time.monotonic() < deadline
            time.sleep(0.1)
    finally:
        session.close()
    path = Path(info.path)
    encoder = 0
    topics: dict[int, str] = {}
    with open(path, "rb") as stream:
        try:
            for record in StreamReader(stream).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    encoder += topics.get(record.channel_id) == KEYS.world_encoder
        except Exception:  # the file ends where the recorder died
            pass
    # Of 3 s recorded, what was flushed (every 0.5 s) is readable: more than the first second
    # of the 565 Hz encoder, even with the writer running behind on a busy machine.
    assert encoder > 565
    listed = fixlab("sessions", "--connect", "tcp/127.0.0.1:1", home=home)  # read the folder
    assert "unclosed" in listed.stdout
    repaired = fixlab("repair", info.name, home=home)
    assert repaired.returncode == 0, repaired.stderr
    assert "marked truncated" in repaired.stdout
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count > 2 * 565
    back = fixlab("up", home=home)
    assert back.returncode == 0 and "recorder" in back.stdout


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("mount") is None,
                    reason="mounting a small tmpfs (a disk that fills up) needs root")
def test_a_full_disk_fails_the_session_not_the_recorder(
        tmp_path: Path, start_service: StartService) -> None:
    disk = tmp_path / "small-disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)]
                      ).returncode != 0:
        pytest.skip("this sandbox does not allow mounting a tmpfs")
    try:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        start_service("router", "--listen", endpoint)
        os.environ["FIXLAB_SESSIONS_DIR"] = str(disk)
        try:
            recorder = start_service("recorder", "--connect", endpoint, "--prefix", "full")
        finally:
            del os.environ["FIXLAB_SESSIONS_DIR"]
        keys = Keys("full")
        session = open_client(endpoint, timeout_s=15)
        try:
            recorder.wait_alive(session, keys, 20)
            answers = query(session, keys.recorder_start + "?name=big;experiment={}")
            assert answers and answers[0].ok is not None
            name = decode(answers[0].ok, SessionInfo).name
            rng = np.random.default_rng(0)
            publisher = session.declare_publisher(
                keys.target_pose, congestion_control=zenoh.CongestionControl.BLOCK)
            for i in range(60):  # 60 x 64 kB of random hex (32 kB compressed) into 1 MB
                noise = rng.integers(0, 256, 32_000, dtype=np.uint8).tobytes().hex().encode()
                publisher.put(b'{"stamp_s": %d, "seq": %d, "x": "%s"}' % (i, i, noise))
                time.sleep(0.02)
            publisher.undeclare()
            time.sleep(1.0)
            # The recorder ended the session itself; a stop names how it ended.
            answers = query(session, keys.recorder_stop + f"?outcome=completed;name={name}",
                            timeout_s=10)
            assert answers and answers[0].error is not None, answers
            assert f"session {name} already ended: failed" in error_text(answers[0].error)
            info = msgspec.json.decode((disk / f"{name}.json").read_bytes(), type=SessionInfo)
            assert info.state == "failed" and "No space left" in info.reason, (info, recorder.log())
            assert recorder.proc.poll() is None
            assert query(session, keys.recorder_sessions)[0].ok is not None  # still serving
        finally:
            session.close()
        assert recorder.stop() == 0
    finally:
        subprocess.run(["umount", "-l", str(disk)])



def test_the_loop_ran_on_direct_links_and_the_session_says_so(
        recorded_run: tuple[SessionInfo, Path]) -> None:
    """A plain `fixlab up` links world, vision and the head controller to each other as
    Zenoh peers (PEER_LINKED); the rest reach the lab through the router, as clients."""
    metadata = read_session(recorded_run[1]).metadata
    modes = {name: json.loads(metadata[f"{CONFIG_METADATA}{name}"]["json"])["mode"]
             for name in ("world", "vision", "head-controller", "target-robot", "recorder")}
    assert modes == {name: "peer" if name in lab.PEER_LINKED else "client" for name in modes}
    assert set(lab.PEER_LINKED) <= set(modes)


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root (or CAP_SYS_NICE)")
def test_the_loops_messages_travel_on_realtime_threads(running_lab: tuple[Path, str]) -> None:
    """World, vision and the head controller keep Zenoh's rx and tx threads on SCHED_FIFO
    under their loops (services.realtime.transport_priority); vision's publisher is there
    too."""
    state = lab.LabState.load(running_lab[0])
    assert state is not None
    by_name = {s.name: s.process() for s in state.services}
    for name in ("world", "vision", "head-controller"):
        proc = by_name[name]
        assert proc is not None, name
        policies: dict[str, set[tuple[int, int]]] = {}
        for thread in proc.threads():
            comm = Path(f"/proc/{proc.pid}/task/{thread.id}/comm").read_text().strip()
            policy = os.sched_getscheduler(thread.id)
            policies.setdefault(comm, set()).add((policy, os.sched_getparam(thread.id)
                                                  .sched_priority))
        transport = {comm: p for comm, p in policies.items() if comm.startswith(("rx-", "tx-"))}
        assert transport, (name, sorted(policies))
        loops = ServiceConfig().realtime_priority
        assert all(p == {(os.SCHED_FIFO, transport_priority(loops))}
                   for p in transport.values()), (name, transport)
        assert (os.SCHED_FIFO, loops) in set().union(*policies.values()), name
