"""The session format as Foxglove reads it (camera fields as foxglove.RawImage, log times on
the Unix epoch), sessions of the old format read as before, and reading sessions without
Zenoh or SAPIEN."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import foxglove
import numpy as np
import pytest
from foxglove.channels import RawImageChannel
from foxglove.messages import RawImage, Timestamp
from mcap.reader import make_reader

from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import CameraField, HeadRecord, RecordEnvelope, SessionInfo
from services.campaign import campaign_sessions
from services.recorder.store import SessionWriter
from services.replay import plan_replay
from services.run_result import analyze_session
from services.sessions import (
    RAW_IMAGE_SCHEMA,
    _messages_in_file_order,
    hlc_epoch_ns,
    openable_path,
    raw_image_data,
    read_session,
)

KEYS = Keys()
# Recorded by the recorder of the fixlab before the session format 2 (a virtual run: a 1 deg
# sinusoid of period 0.6 s, 2 cycles; head record, truth, vision, status, and one field).
OLD_SESSION = Path(__file__).parent.parent / "fixtures" / "session-v1.mcap"
REPO = Path(__file__).parents[2]


def _info(path: Path, state: str = "recording") -> SessionInfo:
    return SessionInfo(name=path.stem, path=str(path), experiment={"kind": "test"},
                       started_at="2026-12-17T00:00:00Z", state=state)


def _field(width: int, height: int, seq: int = 0) -> tuple[bytes, str]:
    pixels = np.arange(width * height, dtype=np.uint8).tobytes()
    meta = CameraField(stamp_s=1.0, seq=seq, exposure_start_s=0.98, exposure_end_s=1.0,
                       width_px=width, height_px=height, focal_mm=24.5, renderer="projection",
                       sub_steps=9, readout_s=0.003)
    return pixels, base64.b64encode(encode(meta)).decode()


def test_hlc_timestamps_are_read_as_zenoh_reads_them() -> None:
    # zenoh 1.10.2's Timestamp.get_time() said 2026-12-17 07:28:54.792795+00:00 for this one.
    ns = hlc_epoch_ns("7720171651739196992/4574bad64cdb9cbf63c00bac60fc3763")
    assert ns is not None and ns // 1000 == 1_797_492_534_792_795
    assert hlc_epoch_ns(None) is None and hlc_epoch_ns("not-a-time/x") is None


def test_fields_are_foxglove_raw_images_as_foxglove_sdk_writes_them(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path, KEYS, _info(path))
    pixels, meta = _field(8, 4)
    hlc = "7720171651739196992/4574bad64cdb9cbf63c00bac60fc3763"
    writer.write(KEYS.world_field, pixels, RecordEnvelope(
        received_s=5.0, hlc=hlc, sender_stamp_s=1.0, sender_seq=0, attachment_b64=meta))
    writer.close(_info(path, "completed"))
    log_ns = hlc_epoch_ns(hlc)
    assert log_ns is not None
    # The oracle: foxglove-sdk's own MCAP writer, given the same image.
    theirs = tmp_path / "foxglove.mcap"
    with foxglove.open_mcap(str(theirs)):
        channel = RawImageChannel(KEYS.world_field)
        channel.log(RawImage(timestamp=Timestamp(sec=log_ns // 10**9, nsec=log_ns % 10**9),
                             frame_id="camera", width=8, height=4, encoding="mono8", step=8,
                             data=pixels), log_time=log_ns)

    def only_field(mcap: Path) -> tuple[str, str, bytes, str, bytes, int]:
        with open(mcap, "rb") as stream:
            schema, channel, message = next(
                (s, c, m) for s, c, m in make_reader(stream).iter_messages()
                if c.topic == KEYS.world_field)
        assert schema is not None
        return (schema.name, schema.encoding, schema.data, channel.message_encoding,
                message.data, message.log_time)

    assert only_field(path) == only_field(theirs)
    recorded = read_session(path).on(KEYS.world_field)[0]
    assert recorded.payload == pixels and recorded.log_time_ns == log_ns
    assert recorded.attachment is not None and json.loads(recorded.attachment)["width_px"] == 8


def test_sessions_are_read_chunk_by_chunk_as_mcaps_reader_reads_them(tmp_path: Path) -> None:
    """The fast reader of the recorder's zstd chunks gives what mcap's own reader gives:
    every message, its topic, RawImage or not, log time and bytes, in file order."""
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path, KEYS, _info(path))
    pixels, meta = _field(160, 120)
    for i in range(3000):  # several 4 MB chunks, fields among the records
        record = HeadRecord(stamp_s=i / 565, seq=i, pan_deg=0.01 * i, visual_error_deg=0,
                            visual_error_age_s=0, increment_deg=0, tracking=True)
        writer.write(KEYS.head_record, encode(record),
                     RecordEnvelope(received_s=i / 565, sender_stamp_s=i / 565, sender_seq=i))
        if i % 10 == 0:
            writer.write(KEYS.world_field, pixels, RecordEnvelope(
                received_s=i / 565, sender_seq=i // 10, attachment_b64=meta))
    writer.close(_info(path, "completed"))
    for session in (path, OLD_SESSION):
        with open(session, "rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            assert summary is not None and len(summary.chunk_indexes) > (1 if session == path
                                                                         else 0)
            theirs = [(c.topic, s is not None and s.name == RAW_IMAGE_SCHEMA, m.log_time,
                       bytes(m.data)) for s, c, m in reader.iter_messages(log_time_order=False)]
            ours = list(_messages_in_file_order(reader, stream))
        assert ours == theirs
    assert len(read_session(path).on(KEYS.world_field)) == 300


def test_a_field_whose_metadata_does_not_fit_is_kept_byte_for_byte(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path, KEYS, _info(path))
    _, meta = _field(8, 4)
    odd = bytes(range(7))  # not 8 x 4 bytes
    writer.write(KEYS.world_field, odd, RecordEnvelope(received_s=1.0, attachment_b64=meta))
    writer.write(KEYS.world_field, b"", RecordEnvelope(received_s=1.1))
    writer.close(_info(path, "completed"))
    assert [m.payload for m in read_session(path).on(KEYS.world_field)] == [odd, b""]
    with pytest.raises(ValueError, match="runs past"):
        raw_image_data(b"\x32\x10abc")


def test_without_hlc_the_log_times_follow_the_recorder_from_the_epoch_start(tmp_path: Path
                                                                              ) -> None:
    """A virtual run's recorder clock may read below zero: its log times are the session's
    start on the epoch plus its own time since, never clamped."""
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path, KEYS, _info(path))
    for i, received in enumerate((-3.0, -2.5, 0.25)):
        record = HeadRecord(stamp_s=-100.0 + i, seq=i, pan_deg=0, visual_error_deg=0,
                            visual_error_age_s=0, increment_deg=0, tracking=True)
        writer.write(KEYS.head_record, encode(record),
                     RecordEnvelope(received_s=received, sender_stamp_s=record.stamp_s,
                                    sender_seq=i))
    writer.close(_info(path, "completed"))
    recorded = read_session(path).on(KEYS.head_record)
    times = np.array([m.log_time_ns for m in recorded])
    assert np.diff(times).tolist() == [500_000_000, 2_750_000_000]
    assert 1.7e18 < times[0] < 3e18  # epoch-like: after 2023, before 2065
    assert [decode(m.payload, HeadRecord).stamp_s for m in recorded] == [-100.0, -99.0, -98.0]


def test_a_session_of_the_old_format_reads_and_analyzes_as_before(tmp_path: Path) -> None:
    recorded = read_session(OLD_SESSION)
    assert recorded.format_version == 1
    field = recorded.on(KEYS.world_field)[0]
    meta = decode(field.attachment or b"", CameraField)
    assert len(field.payload) == meta.width_px * meta.height_px == 640 * 480
    result = analyze_session(OLD_SESSION)
    # What `fixlab analyze` printed for this session before the format changed.
    assert result.summary.gain == pytest.approx(1.182, abs=5e-4)
    assert result.summary.phase_deg == pytest.approx(-73.7, abs=0.05)
    assert result.summary.max_visual_error_deg == pytest.approx(1.198, abs=5e-4)
    plan = plan_replay(OLD_SESSION, prefix="fixlab-replay")
    assert len(plan.messages) == 2425 and plan.messages[0].log_time_ns >= 0


def test_identification_and_analyze_load_neither_zenoh_nor_sapien() -> None:
    script = f"""
import json, sys
from pathlib import Path
from services.session_analysis import identify_sessions
from services.run_result import analyze_session, report
report(analyze_session(Path({str(OLD_SESSION)!r})))
identify_sessions([Path({str(OLD_SESSION)!r})])
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in ("zenoh", "sapien"))))
"""
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []


def test_a_recorders_path_becomes_one_this_machine_opens(tmp_path: Path) -> None:
    """A compose recorder records its container's path (/data/sessions/...); campaign.json
    and the tools use the copy on this machine (the bind mount, a fetched copy)."""
    here = tmp_path / "sessions"
    here.mkdir()
    (here / "a.mcap").write_bytes(b"x")
    assert openable_path("/data/sessions/a.mcap", tmp_path / "none", here) == str(
        here / "a.mcap")
    assert openable_path(str(here / "a.mcap")) == str(here / "a.mcap")
    assert openable_path("/data/sessions/b.mcap", here) == "/data/sessions/b.mcap"
    folder = tmp_path / "campaign"
    (folder / "sessions").mkdir(parents=True)
    (folder / "sessions" / "a.mcap").write_bytes(b"x")
    (folder / "campaign.json").write_text(json.dumps({"runs": [
        {"state": "completed", "session": "/data/sessions/a.mcap"},
        {"state": "failed", "session": "/data/sessions/b.mcap"}]}))
    assert campaign_sessions(folder) == [folder / "sessions" / "a.mcap"]
