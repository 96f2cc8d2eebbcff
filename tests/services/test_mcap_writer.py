"""The recorder's MCAP writer (services/recorder/mcap_writer.py) against mcap's own Writer:
the same calls give the same file, byte for byte, and a session recorded through it reads
back message for message as one recorded through mcap's Writer.add_message."""

from __future__ import annotations

import io
import random
import time
from pathlib import Path
from typing import Any, Protocol

import msgspec
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from protocol.codec import encode
from protocol.keys import Keys
from protocol.messages import (
    CameraField,
    EncoderSample,
    HeadRecord,
    SessionInfo,
    TruthSample,
    VisionError,
)
from services.recorder import store
from services.recorder.core import SessionBook
from services.recorder.mcap_writer import McapWriter
from services.sessions import read_session

KEYS = Keys()
Read = tuple[str, int, int, int, bytes]  # topic, log time, publish time, sequence, data


class _Writes(Protocol):
    def start(self, profile: str = "", library: str = "") -> None: ...
    def register_schema(self, name: str, encoding: str, data: bytes) -> int: ...
    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int: ...
    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None: ...
    def add_metadata(self, name: str, data: dict[str, str]) -> None: ...
    def flush(self) -> None: ...
    def finish(self) -> None: ...


def _drive(writer: _Writes, seed: int, calls: int) -> list[Read]:
    """Random calls, as a recorder makes them (schemas and channels registered as keys
    first arrive, metadata and flushes between messages, times out of order); what was
    added, in order."""
    rng = random.Random(seed)
    writer.start(profile="fixlab", library="fixlab test")
    writer.add_metadata("fixlab.session", {"name": "s"})
    schema = writer.register_schema("fixlab.A", "jsonschema", b'{"type": "object"}')
    topics = {writer.register_channel("fixlab/a", "json", schema): "fixlab/a"}
    added: list[Read] = []
    for i in range(calls):
        roll = rng.random()
        if roll < 0.003:
            topic = f"fixlab/k{i}"
            topics[writer.register_channel(topic, "json", rng.choice([0, schema]))] = topic
        elif roll < 0.005:
            writer.register_schema(f"fixlab.S{i}", "jsonschema", b"{}" * rng.randint(0, 40))
        elif roll < 0.007:
            writer.add_metadata(f"fixlab.config.k{i}", {"json": str(i)})
        elif roll < 0.01:
            writer.flush()
        else:
            channel = rng.choice(list(topics))
            message = (topics[channel], rng.randint(0, 2**63), rng.randint(0, 2**64 - 1),
                       rng.randint(0, 2**32 - 1), rng.randbytes(rng.randint(0, 300)))
            writer.add_message(channel, message[1], message[4], message[2], message[3])
            added.append(message)
    writer.finish()
    return added


def _read(data: bytes) -> list[Read]:
    """Every message as mcap's reader gives it, in file order."""
    reader = make_reader(io.BytesIO(data))
    return [(channel.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
            for _, channel, m in reader.iter_messages(log_time_order=False)]


@pytest.mark.parametrize("chunk_bytes", [1, 700, 8192, 4 * 2**20])
def test_the_same_calls_write_the_same_file_as_mcaps_writer(chunk_bytes: int) -> None:
    for seed in range(3):
        ours, theirs = io.BytesIO(), io.BytesIO()
        added = _drive(McapWriter(ours, chunk_bytes), seed, 2500)
        assert _drive(Writer(theirs, chunk_size=chunk_bytes,
                             compression=CompressionType.ZSTD), seed, 2500) == added
        assert ours.getvalue() == theirs.getvalue()
        assert _read(ours.getvalue()) == added  # and it holds what was given, in order
        summary = make_reader(io.BytesIO(ours.getvalue())).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(added)


def test_a_file_without_messages_is_mcaps_too() -> None:
    ours, theirs = io.BytesIO(), io.BytesIO()
    writers: list[_Writes] = [McapWriter(ours, 1024), Writer(theirs, chunk_size=1024)]
    for writer in writers:
        writer.start(profile="fixlab", library="x")
        writer.register_channel("fixlab/a", "json", writer.register_schema("A", "jsonschema",
                                                                           b"{}"))
        writer.add_metadata("m", {"k": "v"})
        writer.flush()
        writer.finish()
    assert ours.getvalue() == theirs.getvalue()
    assert _read(ours.getvalue()) == []


def _lab_messages(n: int) -> list[tuple[str, bytes, bytes | None, float, str | None]]:
    """A few seconds of the lab as the recorder hears it: the head's record, the encoder,
    the truth and the vision error (HLC-stamped, as Zenoh delivers them, on half), camera
    fields with their metadata attached, a gap and a sender that restarted."""
    out: list[tuple[str, bytes, bytes | None, float, str | None]] = []
    hlc_0 = 7720171651739196992
    for i in range(n):
        t_s = i / 565
        seq = i if i < n // 2 else i + 50_000  # a sender that restarted halfway
        if i == n // 3:
            continue  # lost: a gap
        hlc = f"{hlc_0 + int(t_s * 2**32)}/4574bad64cdb9cbf" if i % 2 else None
        received_s = 5.0 + t_s
        out.append((KEYS.head_record, encode(HeadRecord(
            stamp_s=1000 + t_s, seq=seq, pan_deg=0.01 * i, visual_error_deg=-0.002 * i,
            visual_error_age_s=0.016, increment_deg=1e-7 * i, tracking=i % 50 != 0)),
            None, received_s, hlc))
        out.append((KEYS.world_encoder, encode(EncoderSample(stamp_s=t_s, seq=seq,
                                                             pan_deg=0.01 * i)),
                    None, received_s + 1e-4, hlc))
        if i % 6 == 0:
            out.append((KEYS.world_truth, encode(TruthSample(
                stamp_s=t_s, seq=i // 6, target_deg=0.02 * i, pan_deg=0.01 * i,
                radius_m=1.34)), None, received_s + 2e-4, hlc))
        if i % 9 == 0:
            out.append((KEYS.vision_error, encode(VisionError(
                stamp_s=t_s - 250, seq=i // 9, visual_error_deg=0.001 * i, score=0.99,
                lost=False, exposure_s=t_s - 250.05, processing_s=0.0004, field_seq=i // 9,
                focal_mm=24.5, u_px=319.5)), None, received_s + 3e-4, hlc))
            meta = CameraField(stamp_s=t_s, seq=i // 9, exposure_start_s=t_s - 0.017,
                               exposure_end_s=t_s, width_px=8, height_px=4, focal_mm=24.5,
                               renderer="projection", sub_steps=9, readout_s=0.003)
            out.append((KEYS.world_field, bytes((i + j) % 256 for j in range(32)),
                        encode(meta), received_s + 4e-4, hlc))
    out.append(("fixlab/not-a-protocol-key", b"\x00raw bytes", None, 99.0, None))
    return out


def _record(folder: Path, chunk_bytes: int, monkeypatch: pytest.MonkeyPatch,
            writer_class: Any) -> tuple[Path, SessionInfo]:
    monkeypatch.setattr(store, "CHUNK_BYTES", chunk_bytes)
    monkeypatch.setattr(store, "McapWriter", writer_class)
    monkeypatch.setattr(time, "time_ns", lambda: 1_797_000_000_000_000_000)
    path = folder / "s.mcap"
    info = SessionInfo(name="s", path=str(path), experiment={"kind": "test"},
                       started_at="2026-12-17T00:00:00Z", state="recording", frames=2)
    writer = store.SessionWriter(path, KEYS, info)
    writer.add_config("world", {"renderer": "projection"})
    book = SessionBook(KEYS, frames=2)
    messages = _lab_messages(3000)
    for i, (key, payload, attachment, received_s, hlc) in enumerate(messages):
        writer.record(book, key, payload, attachment, received_s, hlc)
        if i == len(messages) // 2:
            writer.flush()  # as the live recorder does every half second
    ended = msgspec.structs.replace(info, state="completed", **book.tallies())
    return path, writer.close(ended)


@pytest.mark.parametrize("chunk_bytes", [4096, 4 * 2**20])
def test_a_session_reads_back_as_one_written_through_mcaps_writer(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, chunk_bytes: int) -> None:
    (tmp_path / "ours").mkdir()
    (tmp_path / "mcap").mkdir()
    with monkeypatch.context() as patch:
        ours, ours_info = _record(tmp_path / "ours", chunk_bytes, patch, McapWriter)
    with monkeypatch.context() as patch:  # mcap's Writer, each message by its add_message
        theirs, theirs_info = _record(tmp_path / "mcap", chunk_bytes, patch,
                                      lambda stream, chunk_size: Writer(
                                          stream, chunk_size=chunk_size,
                                          compression=CompressionType.ZSTD))
    read = _read(ours.read_bytes())
    assert read == _read(theirs.read_bytes())
    assert ours.read_bytes() == theirs.read_bytes()
    topics = {topic for topic, *_ in read}
    assert {KEYS.head_record, KEYS.world_field, "fixlab-recorder/envelope/" + KEYS.head_record,
            "fixlab/not-a-protocol-key"} <= topics
    assert msgspec.structs.replace(ours_info, path=theirs_info.path) == theirs_info
    assert ours_info.gaps and ours_info.seq_resets
    # services/sessions.py reads the two the same too: payloads, envelopes, attachments.
    mine, reference = read_session(ours), read_session(theirs)
    assert mine.metadata == reference.metadata
    for key in topics:
        assert [(m.payload, m.envelope, m.log_time_ns) for m in mine.on(key)] == [
            (m.payload, m.envelope, m.log_time_ns) for m in reference.on(key)]
    fields = [msgspec.json.decode(m.attachment or b"", type=CameraField) for m in
              mine.on(KEYS.world_field)]
    assert [f.seq for f in fields] == list(range(0, 3000 // 9 + 1, 2))  # frames=2: even ones
