"""The recorder's MCAP writer (services/recorder/mcap_writer.py) against mcap's own Writer:
the same calls give the same file, byte for byte; a session recorded as the recorder records
it (samples held, chunks at zstd's level 1) reads back, record for record, as one recorded
through mcap's Writer.add_message a sample at a time, and at mcap's zstd level is the same
file."""

from __future__ import annotations

import contextlib
import errno
import io
import logging
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, Protocol

import msgspec
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import ChunkIndex, Footer, Message, MetadataIndex, SummaryOffset
from mcap.stream_reader import StreamReader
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
from services.bus import Sample
from services.recorder import recording, store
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


def _record(folder: Path, monkeypatch: pytest.MonkeyPatch, writer_class: Any, *,
            chunk_bytes: int, held: int) -> tuple[Path, SessionInfo]:
    """The lab's messages recorded as the recorder records them (Recording.write, a flush
    halfway as the live recorder makes them), through `writer_class`, `held` at a time."""
    monkeypatch.setattr(store, "CHUNK_BYTES", chunk_bytes)
    monkeypatch.setattr(store, "McapWriter", writer_class)
    monkeypatch.setattr(recording, "HELD_SAMPLES", held)
    monkeypatch.setattr(time, "time_ns", lambda: 1_797_000_000_000_000_000)
    path = folder / "s.mcap"
    info = SessionInfo(name="s", path=str(path), experiment={"kind": "test"},
                       started_at="2026-12-17T00:00:00Z", state="recording", frames=2)
    writer = store.SessionWriter(path, KEYS, info)
    writer.add_config("world", {"renderer": "projection"})
    session = recording.Recording(writer, info, SessionBook(KEYS, frames=2), 0.0, None)
    log = logging.getLogger("test")
    messages = _lab_messages(3000)
    for i, (key, payload, attachment, received_s, hlc) in enumerate(messages):
        session.write(Sample(key, payload, attachment, hlc, received_s), log)
        if i == len(messages) // 2:
            session.flush(log)
    return path, session.close("completed", "", 10.0, None, log)


def _mcaps_writer(stream: IO[bytes], chunk_size: int, zstd_level: int = 3) -> Writer:
    """mcap's own Writer, as SessionWriter makes its writer (at mcap's zstd level)."""
    return Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)


def _records(path: Path) -> list[object]:
    """Every record of a file, chunks opened, but those that say where things are in the
    file or how large a compressed chunk is (which the zstd level changes)."""
    with open(path, "rb") as stream:
        return [r for r in StreamReader(stream).records
                if not isinstance(r, ChunkIndex | MetadataIndex | SummaryOffset | Footer)]


@pytest.mark.parametrize("chunk_bytes", [4096, 4 * 2**20])
def test_a_session_reads_back_as_one_written_through_mcaps_writer(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, chunk_bytes: int) -> None:
    (tmp_path / "ours").mkdir()
    (tmp_path / "mcap").mkdir()
    with monkeypatch.context() as patch:  # as the recorder writes, samples held
        ours, ours_info = _record(tmp_path / "ours", patch, McapWriter,
                                  chunk_bytes=chunk_bytes, held=recording.HELD_SAMPLES)
    with monkeypatch.context() as patch:  # mcap's Writer.add_message, each sample at once
        theirs, theirs_info = _record(tmp_path / "mcap", patch, _mcaps_writer,
                                      chunk_bytes=chunk_bytes, held=1)
    read = _read(ours.read_bytes())
    assert read == _read(theirs.read_bytes())
    assert _records(ours) == _records(theirs)  # schemas, channels, chunks' records, summary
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


def test_at_mcaps_zstd_level_a_session_is_mcaps_file_byte_for_byte(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "ours").mkdir()
    (tmp_path / "mcap").mkdir()
    with monkeypatch.context() as patch:
        patch.setattr(store, "ZSTD_LEVEL", 3)
        ours, _ = _record(tmp_path / "ours", patch, McapWriter, chunk_bytes=4096,
                          held=recording.HELD_SAMPLES)
    with monkeypatch.context() as patch:
        theirs, _ = _record(tmp_path / "mcap", patch, _mcaps_writer, chunk_bytes=4096, held=1)
    assert ours.read_bytes() == theirs.read_bytes()


def test_a_flush_hands_the_held_samples_to_the_os(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    info = SessionInfo(name="s", path=str(path), experiment={}, started_at="",
                       state="recording")
    session = recording.Recording(store.SessionWriter(path, KEYS, info), info,
                                  SessionBook(KEYS), 0.0, None)
    log = logging.getLogger("test")
    head = [m for m in _lab_messages(200) if m[0] == KEYS.head_record][:50]
    assert len(head) < recording.HELD_SAMPLES  # all of them held
    for key, payload, attachment, received_s, hlc in head:
        session.write(Sample(key, payload, attachment, hlc, received_s), log)
    session.flush(log)
    assert session.book.counts[KEYS.head_record] == 50
    messages: list[Message] = []
    # The file as a recorder killed now would leave it (it ends there: no summary, footer).
    with open(path, "rb") as stream, contextlib.suppress(EndOfFile):
        for record in StreamReader(stream).records:
            if isinstance(record, Message):
                messages.append(record)
    assert [m.data for m in messages[:50]] == [payload for _, payload, *_ in head]
    assert len(messages) == 51  # and their envelopes' batch


def _disk_full_at_chunk(n: int) -> Callable[[McapWriter], None]:
    """McapWriter._finish_chunk, failing as a full disk does at the n-th chunk (with
    messages) to finish."""
    finish, chunks = McapWriter._finish_chunk, [0]

    def finish_chunk(writer: McapWriter) -> None:
        chunks[0] += bool(writer._index)
        if chunks[0] == n and writer._index:
            raise OSError(errno.ENOSPC, "No space left on device")
        finish(writer)

    return finish_chunk


def test_a_failed_write_ends_the_session_as_a_write_at_a_time_would(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    infos = []
    for held in (recording.HELD_SAMPLES, 1):
        (tmp_path / str(held)).mkdir()
        with monkeypatch.context() as patch:
            patch.setattr(McapWriter, "_finish_chunk", _disk_full_at_chunk(3))
            infos.append(_record(tmp_path / str(held), patch, McapWriter, chunk_bytes=8192,
                                 held=held)[1])
    ours, one_at_a_time = infos
    assert ours.state == "failed" and "disk full" in ours.reason
    # The same samples counted (none after the failed one), the same reason.
    assert msgspec.structs.replace(ours, path=one_at_a_time.path) == one_at_a_time
    assert 0 < sum(ours.message_counts.values()) < len(_lab_messages(3000))
