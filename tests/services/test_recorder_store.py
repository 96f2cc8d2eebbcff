"""Sessions on disk, without Zenoh: what is kept and counted, the MCAP layout, repair, and
the errors for files that are not good sessions."""

import base64
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from protocol.codec import encode
from protocol.keys import Keys
from protocol.messages import (
    CameraField,
    HeadRecord,
    RecordEnvelope,
    SessionInfo,
    TargetPose,
)
from services.recorder import store
from services.recorder.core import SessionBook, sender_stamp, session_name
from services.recorder.store import (
    SessionError,
    SessionWriter,
    list_sessions,
    read_session,
    repair,
    resolve,
)
from services.sessions import ENVELOPE_PREFIX

KEYS = Keys()
HLC_0 = 7720171651739196992  # a Zenoh HLC time: 2026-12-17T07:28:54.792795Z (zenoh says)


def info(path: Path, state: str = "recording") -> SessionInfo:
    return SessionInfo(name=path.stem, path=str(path), experiment={"kind": "test"},
                       started_at="2026-12-13T00:00:00Z", state=state)


def test_gaps_and_frames() -> None:
    book = SessionBook(KEYS, frames=3)
    for seq in (0, 1, 2, 5, 6):
        assert book.admit(KEYS.head_record, seq)
    assert book.gaps[KEYS.head_record] == 2 and book.counts[KEYS.head_record] == 5
    assert book.admit(KEYS.head_record, 3)  # late, out of order: its gap is filled
    assert book.gaps[KEYS.head_record] == 1
    kept = [seq for seq in range(10) if book.admit(KEYS.world_field, seq)]
    assert kept == [0, 3, 6, 9] and book.frames_skipped == 6
    assert book.gaps[KEYS.world_field] == 0  # skipped by choice is not lost


def test_sender_stamp_and_names() -> None:
    record = HeadRecord(stamp_s=12.5, seq=7, pan_deg=0, visual_error_deg=0,
                        visual_error_age_s=0, increment_deg=0, tracking=True)
    assert sender_stamp(encode(record)) == (12.5, 7)
    assert sender_stamp(b"\x00\xff raw") == (None, None)
    assert session_name("sinusoid 1deg/1s!", "20261213T000000Z") == (
        "20261213T000000Z-sinusoid-1deg-1s")


def write_session(path: Path, n: int = 50) -> None:
    writer = SessionWriter(path, KEYS, info(path))
    writer.add_config("world", {"renderer": "projection"})
    for i in range(n):
        pose = TargetPose(stamp_s=10 + i * 0.02, seq=i, target_deg=0.1 * i, radius_m=1.34)
        writer.write(KEYS.target_pose, encode(pose),
                     RecordEnvelope(received_s=20 + i * 0.02, hlc=f"{HLC_0 + i}/abc",
                                    sender_stamp_s=pose.stamp_s, sender_seq=i))
    meta = CameraField(stamp_s=1, seq=0, exposure_start_s=0.98, exposure_end_s=1.0,
                       width_px=4, height_px=2, focal_mm=24.5, renderer="projection",
                       sub_steps=9, readout_s=0.003)
    writer.write(KEYS.world_field, bytes(range(8)), RecordEnvelope(
        received_s=21.5, sender_stamp_s=1.0, sender_seq=0,
        attachment_b64=base64.b64encode(encode(meta)).decode()))
    writer.close(info(path, "completed"))


def test_mcap_layout_read_by_the_mcap_library_alone(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write_session(path)
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.topic: c for c in summary.channels.values()}
        pose = topics[KEYS.target_pose]
        assert pose.message_encoding == "json"
        schema = summary.schemas[pose.schema_id]
        assert schema.encoding == "jsonschema" and b"target_deg" in schema.data
        assert topics[KEYS.world_field].message_encoding == "protobuf"
        assert summary.schemas[topics[KEYS.world_field].schema_id].name == "foxglove.RawImage"
        assert ENVELOPE_PREFIX + KEYS.target_pose in topics
        counts = summary.statistics.channel_message_counts
        assert counts[pose.id] == 50
        messages = [(c.topic, m) for _, c, m in reader.iter_messages()]
        first = next(m for topic, m in messages if topic == KEYS.target_pose)
        assert first.sequence == 0  # the HLC time, in µs as zenoh prints it:
        assert first.log_time // 1000 == 1_797_492_534_792_795
        assert first.publish_time == first.log_time  # the sender's stamp is in the payload
        metadata = {m.name for m in reader.iter_metadata()}
        assert {"fixlab.session", "fixlab.config.world", "fixlab.outcome"} <= metadata
    recorded = read_session(path)
    field = recorded.on(KEYS.world_field)[0]
    assert field.payload == bytes(range(8)) and field.attachment is not None
    assert json.loads(field.attachment)["width_px"] == 4
    assert recorded.on(KEYS.target_pose)[3].envelope.hlc == f"{HLC_0 + 3}/abc"


def test_never_overwrites_and_lists(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write_session(path)
    with pytest.raises(FileExistsError):
        SessionWriter(path, KEYS, info(path))
    (tmp_path / "dead.mcap").write_bytes(b"\x89MCAP0\r\n")
    states = {s.name: s.state for s in list_sessions(tmp_path)}
    assert states == {"s": "completed", "dead": "unclosed"}
    assert resolve("s", tmp_path) == path
    with pytest.raises(SessionError, match="no session 'nope'"):
        resolve("nope", tmp_path)


def test_bad_files_are_clear_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    junk = tmp_path / "junk.mcap"
    junk_bytes = os.urandom(4000)
    junk.write_bytes(junk_bytes)
    with pytest.raises(SessionError, match="cannot read"):
        read_session(junk)
    future = tmp_path / "future.mcap"
    with monkeypatch.context() as patch:  # a file from a fixlab that speaks protocol 99
        patch.setattr(store, "PROTOCOL_VERSION", 99)
        write_session(future)
    with pytest.raises(SessionError, match="protocol version 99"):
        read_session(future)
    assert junk.read_bytes() == junk_bytes  # nothing overwritten


def test_a_killed_writer_leaves_flushed_chunks_and_repair_closes_the_file(
        tmp_path: Path) -> None:
    # A real process writes and flushes, then is SIGKILLed before closing the session.
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(Path(__file__).resolve().parents[2])!r})
        from pathlib import Path
        from protocol.codec import encode
        from protocol.keys import Keys
        from protocol.messages import RecordEnvelope, SessionInfo, TargetPose
        from services.recorder.store import SessionWriter
        keys = Keys(); path = Path({str(path)!r})
        info = SessionInfo(name="killed", path=str(path), experiment={{}}, started_at="",
                           state="recording")
        writer = SessionWriter(path, keys, info)
        for i in range(300):
            m = TargetPose(stamp_s=i * 0.02, seq=i, target_deg=0.0, radius_m=1.34)
            writer.write(keys.target_pose, encode(m), RecordEnvelope(received_s=i * 0.02,
                         sender_stamp_s=m.stamp_s, sender_seq=i))
            if i == 199:
                writer.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert done.returncode == -signal.SIGKILL
    with open(path, "rb") as stream:  # the mcap library's stream reader reads what was flushed
        records = []
        try:
            for record in StreamReader(stream).records:
                records.append(record)
        except Exception:  # the file ends mid-stream: that is what a crash leaves
            pass
    # The 200 flushed poses (and their envelopes) are there; the rest died with the process.
    topics = {r.id: r.topic for r in records if isinstance(r, Channel)}
    on = [topics[r.channel_id] for r in records if isinstance(r, Message)]
    assert on.count(KEYS.target_pose) == 200
    assert on.count(ENVELOPE_PREFIX + KEYS.target_pose) == 1  # one batch of 200 envelopes
    with pytest.raises(SessionError):
        read_session(path)  # not a closed MCAP file
    repaired, repaired_info = repair(path)
    assert repaired_info.state == "truncated" and repaired_info.message_counts[
        KEYS.target_pose] == 200
    recorded = read_session(repaired)
    assert len(recorded.on(KEYS.target_pose)) == 200
    assert path.with_suffix(".mcap.truncated").exists()
    assert {s.name: s.state for s in list_sessions(tmp_path)}["killed"] == "truncated"
    with pytest.raises(SessionError, match="repaired before"):
        repair(repaired)
