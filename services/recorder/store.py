"""Sessions on disk: writing one MCAP file per session and a JSON summary beside it, and
repairing a file whose recorder died. The format, and reading it, are services/sessions.py.

The writer finishes a chunk at least every second, so a recorder killed mid-session leaves
a file whose data up to the last chunk a stream reader can read; `repair` rewrites it whole.

The summary JSON is written when the session opens, padded to SUMMARY_RESERVE_BYTES, and
rewritten in place when it ends: a session that ends because the disk is full still says so
in its summary (rewriting allocated bytes needs no free space).
"""

from __future__ import annotations

import base64
import errno
import json
import os
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import msgspec
from foxglove.messages import RawImage, Timestamp
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from protocol import PROTOCOL_VERSION
from protocol.codec import encode, json_schema
from protocol.keys import Keys
from protocol.messages import (
    REPLY_TYPES,
    STATUS_TYPES,
    STREAM_TYPES,
    CameraField,
    EnvelopeBatch,
    RecordEnvelope,
    SessionInfo,
    SessionTiming,
)
from services.bus import Sample
from services.recorder.core import SessionBook, sender_stamp, session_name
from services.recorder.mcap_writer import McapWriter
from services.sessions import (
    CONFIG_METADATA,
    ENVELOPE_PREFIX,
    FORMAT_VERSION,
    OUTCOME_METADATA,
    PROFILE,
    RAW_IMAGE_SCHEMA,
    SESSION_METADATA,
    TIMING_METADATA,
    hlc_epoch_ns,
)

# Readers and the recorder found these here before services/sessions.py held them.
from services.sessions import Recorded as Recorded
from services.sessions import SessionError as SessionError
from services.sessions import SessionFile as SessionFile
from services.sessions import list_sessions as list_sessions
from services.sessions import read_session as read_session
from services.sessions import resolve as resolve
from services.sessions import sessions_dir as sessions_dir
from services.sessions import summary_path as summary_path

CHUNK_BYTES = 4 * 1024 * 1024
# zstd's level 1, not mcap's 3: on a virtual run's messages a chunk takes 0.58 us a message
# to finish, not 0.91, and the file is 4 % smaller. The records are the same.
ZSTD_LEVEL = 1
MAX_BATCH = 2000  # envelopes held before a batch is written anyway
SUMMARY_RESERVE_BYTES = 16 * 1024  # a SessionInfo is a few kB
CAMERA_FRAME = "camera"  # the frame_id of the camera fields' RawImage


def describe_os_error(exc: BaseException) -> str:
    """An OSError as a reason a person reads ("disk full" first when it is that)."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"disk full ({exc.strerror})"
    return (exc.strerror if isinstance(exc, OSError) and exc.strerror else None) or str(exc)


class SessionWriter:
    """Writes one session. Never overwrites: the file is created exclusively."""

    def __init__(self, path: Path, keys: Keys, info: SessionInfo) -> None:
        self.path = path
        self.keys = keys
        self._field_key = keys.world_field  # asked of every message
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(path, "xb")  # noqa: SIM115 (closed in close())
        try:  # the summary's room, taken now: it must be writable on a full disk later
            write_summary(path, info, reserve=SUMMARY_RESERVE_BYTES)
        except OSError:
            self._file.close()
            path.unlink(missing_ok=True)
            raise
        # mcap's Writer's records (at its zstd level, its file byte for byte), at a fraction
        # of its cost per message.
        self._writer = McapWriter(self._file, CHUNK_BYTES, ZSTD_LEVEL)
        self._writer.start(profile=PROFILE, library="fixlab")
        self._add_message = self._writer.add_message
        self._channels: dict[str, tuple[int, int]] = {}  # key -> (channel, envelope channel)
        self._schemas: dict[str, int] = {}
        self._writer.add_metadata(SESSION_METADATA, {
            "name": info.name, "experiment": json.dumps(info.experiment),
            "started_at": info.started_at, "frames": str(info.frames),
            "protocol_version": str(PROTOCOL_VERSION), "format_version": str(FORMAT_VERSION)})
        # Where a sample has no HLC timestamp, its log time is the session's start on the
        # epoch plus the recorder's time since its first sample (virtual runs: their time).
        self._epoch_start_ns = time.time_ns()
        self._clock_start_s: float | None = None
        envelope = json.dumps(json_schema(EnvelopeBatch)).encode()
        self._envelope_schema = self._writer.register_schema(
            "fixlab.EnvelopeBatch", "jsonschema", envelope)
        self._pending: dict[str, _Batch] = {}  # per key, the envelopes not yet written

    def add_config(self, service: str, config: dict[str, Any]) -> None:
        self._writer.add_metadata(f"{CONFIG_METADATA}{service}",
                                  {"json": json.dumps(config, sort_keys=True)})

    def _schema(self, type_name: str, schema: dict[str, Any]) -> int:
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                f"fixlab.{type_name}", "jsonschema", json.dumps(schema).encode())
        return self._schemas[type_name]

    def _channel(self, key: str, payload: bytes) -> tuple[int, int]:
        if key not in self._channels:
            name = self.keys.name_of(key)
            kind = (STREAM_TYPES.get(name or "") or STATUS_TYPES.get(name or "")
                    or REPLY_TYPES.get(name or ""))
            if key == self.keys.world_field:
                raw = RawImage.get_schema()
                schema_id = self._writer.register_schema(raw.name, raw.encoding, raw.data)
                encoding = "protobuf"
                assert raw.name == RAW_IMAGE_SCHEMA
            elif kind is not None:
                schema_id = self._schema(kind.__name__, json_schema(kind))
                encoding = "json"
            else:  # a key the protocol does not know: kept as it came
                schema_id = 0
                encoding = "json" if payload[:1] in (b"{", b"[") else "application/octet-stream"
            channel = self._writer.register_channel(key, encoding, schema_id)
            envelope = self._writer.register_channel(ENVELOPE_PREFIX + key, "json",
                                                     self._envelope_schema)
            self._channels[key] = (channel, envelope)
        return self._channels[key]

    def write(self, key: str, payload: bytes, envelope: RecordEnvelope) -> None:
        channels = self._channels.get(key) or self._channel(key, payload)
        # The log time, on the epoch: the HLC timestamp, else the recorder's clock from the
        # session's start (never before the epoch). (Here, not in a method: it is per message.)
        hlc = hlc_epoch_ns(envelope.hlc) if envelope.hlc else None
        if hlc is not None:
            log_ns = hlc
        else:
            start_s = self._clock_start_s
            if start_s is None:
                start_s = self._clock_start_s = envelope.received_s
            log_ns = self._epoch_start_ns + round((envelope.received_s - start_s) * 1e9)
            if log_ns < 0:
                log_ns = 0
        if key == self._field_key:
            payload = _raw_image(payload, envelope, log_ns)
        sequence = (envelope.sender_seq or 0) & 0xFFFFFFFF
        # publish_time: the senders' own stamps are on their own clocks (kept in the payload
        # and the envelope); MCAP asks for the log time where no other is known.
        self._add_message(channels[0], log_ns, payload, log_ns, sequence)
        batch = self._pending.get(key)
        if batch is None:
            batch = self._pending[key] = _Batch(log_ns, sequence)
        envelopes = batch.envelopes
        envelopes.append(envelope)
        if len(envelopes) >= MAX_BATCH:
            self._write_envelopes(key)

    def record(self, book: SessionBook, key: str, payload: bytes, attachment: bytes | None,
               received_s: float, hlc: str | None) -> None:
        """Record one message as it arrived, if the session keeps it (see SessionBook)."""
        self.record_all(book, (Sample(key, payload, attachment, hlc, received_s),))

    def record_all(self, book: SessionBook, samples: Iterable[Sample]) -> None:
        """Record each sample in turn, as record() does (one call for many: the recorder's
        cost is per message). After an OSError the rest are not recorded, nor counted."""
        write, is_field, admit = self.write, book.is_field, book.admit
        for sample in samples:
            key, attachment = sample.key, sample.attachment
            # A camera field's stamp and sequence number are in its attachment.
            stamp, seq = sender_stamp((attachment or b"") if is_field(key) else sample.payload)
            if admit(key, seq):
                write(key, sample.payload, RecordEnvelope(
                    received_s=sample.received_s, hlc=sample.hlc, sender_stamp_s=stamp,
                    sender_seq=seq, attachment_b64=(base64.b64encode(attachment).decode()
                                                    if attachment is not None else None)))

    def _write_envelopes(self, key: str) -> None:
        batch = self._pending.pop(key, None)
        if batch is not None:
            self._add_message(self._channels[key][1], batch.log_ns,
                              encode(EnvelopeBatch(envelopes=batch.envelopes)), batch.log_ns,
                              batch.sequence)

    def flush(self) -> None:
        """Finish the chunk in progress, envelopes included, and hand it to the OS (it
        survives a SIGKILL of the recorder)."""
        for key in list(self._pending):
            self._write_envelopes(key)
        self._writer.flush()

    def close(self, info: SessionInfo, timing: SessionTiming | None = None) -> SessionInfo:
        """Finish the file (with the timing the run had, when given) and write the summary;
        returns the session as it really ended (failed, with the first reason, when the file
        could not be finished). The summary is written whatever happened to the file."""
        failure: BaseException | None = None
        try:
            for key in list(self._pending):
                self._write_envelopes(key)
            if timing is not None:
                self._writer.add_metadata(TIMING_METADATA,
                                          {"json": msgspec.json.encode(timing).decode()})
            self._writer.add_metadata(OUTCOME_METADATA, _outcome_metadata(info))
            self._writer.finish()
        except Exception as exc:  # OSError, or the writer's state after one
            failure = exc
        try:
            self._file.close()  # flushes the buffer: a full disk shows here too
        except OSError as exc:
            failure = failure or exc
        if failure is not None:
            reason = (info.reason if info.state == "failed" and info.reason else
                      f"finishing {self.path.name} failed: {describe_os_error(failure)}")
            info = msgspec.structs.replace(info, state="failed", reason=reason)
        write_summary(self.path, info)
        return info


class _Batch:
    """A key's envelopes not yet written, and its first message's log time and sequence
    number (the batch record's own)."""

    __slots__ = ("envelopes", "log_ns", "sequence")

    def __init__(self, log_ns: int, sequence: int) -> None:
        self.log_ns, self.sequence = log_ns, sequence
        self.envelopes: list[RecordEnvelope] = []


def _raw_image(pixels: bytes, envelope: RecordEnvelope, log_ns: int) -> bytes:
    """A camera field as a protobuf foxglove.RawImage (mono8), its pixels byte for byte; the
    size from the field's metadata, or one row where that does not fit the bytes."""
    width, height = len(pixels), 1
    try:
        meta = msgspec.json.decode(base64.b64decode(envelope.attachment_b64 or ""),
                                   type=CameraField)
        if meta.width_px * meta.height_px == len(pixels):
            width, height = meta.width_px, meta.height_px
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError):
        pass  # kept as it came; the reader gives back the same bytes
    stamp = Timestamp(sec=log_ns // 1_000_000_000, nsec=log_ns % 1_000_000_000)
    return RawImage(timestamp=stamp, frame_id=CAMERA_FRAME, width=width, height=height,
                    encoding="mono8", step=width, data=pixels).encode()


def _outcome_metadata(info: SessionInfo) -> dict[str, str]:
    return {"state": info.state, "reason": info.reason, "duration_s": repr(info.duration_s),
            "message_counts": json.dumps(info.message_counts),
            "gaps": json.dumps(info.gaps), "seq_resets": json.dumps(info.seq_resets)}


def open_session(folder: Path, keys: Keys, requested_name: str, experiment: dict[str, Any],
                 frames: int) -> tuple[SessionWriter, SessionInfo]:
    """Start a session file in `folder`, named by the start time and `requested_name`;
    two recordings never write the same file (a taken name gets -2, -3, ...). OSError when
    the folder cannot take it."""
    started = time.gmtime()
    base = session_name(requested_name, time.strftime("%Y%m%dT%H%M%SZ", started))
    for attempt in range(1, 100):
        name = base if attempt == 1 else f"{base}-{attempt}"
        path = folder / f"{name}.mcap"
        info = SessionInfo(name=name, path=str(path),
                           experiment={str(k): str(v) for k, v in experiment.items()},
                           started_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", started),
                           state="recording", frames=frames)
        try:
            return SessionWriter(path, keys, info), info
        except FileExistsError:
            continue
    raise FileExistsError(f"no free file name for {base} in {folder}")


def write_summary(path: Path, info: SessionInfo, *, reserve: int = 0) -> None:
    """The session's summary JSON beside it, padded with spaces to `reserve` bytes. Where a
    summary at least as large exists (the one reserved at the start), it is rewritten in
    place, which needs no free space."""
    data = msgspec.json.format(msgspec.json.encode(info)) + b"\n"
    target = summary_path(path)
    try:
        fd = os.open(target, os.O_WRONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        fd = -1
    if fd >= 0:
        try:
            if os.fstat(fd).st_size >= len(data):
                padded = data.ljust(max(reserve, len(data)))
                os.write(fd, padded)
                os.ftruncate(fd, len(padded))
                return
        finally:
            os.close(fd)
    tmp = target.with_suffix(".json.tmp")
    try:
        tmp.write_bytes(data.ljust(reserve))
        tmp.replace(target)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def _readable(path: Path) -> bool:
    """Whether a file is a whole MCAP file (its summary at the end can be read)."""
    try:
        with open(path, "rb") as stream:
            return make_reader(stream).get_summary() is not None
    except Exception:  # mcap, zstd and OS errors alike: not whole
        return False


@dataclass
class _Salvage:
    """What a stream reader still reads of a session file."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: list[Metadata]
    messages: list[Message]


def _salvage(path: Path) -> _Salvage:
    found = _Salvage({}, {}, [], [])
    try:
        with open(path, "rb") as stream:
            for record in StreamReader(stream, skip_magic=False).records:
                if isinstance(record, Schema):
                    found.schemas[record.id] = record
                elif isinstance(record, Channel):
                    found.channels[record.id] = record
                elif isinstance(record, Metadata):
                    found.metadata.append(record)
                elif isinstance(record, Message):
                    found.messages.append(record)
    except (McapError, OSError, ValueError, EOFError, AssertionError):
        pass  # the file ends mid-record: keep what came before
    except Exception as exc:  # zstd errors and the like, from a chunk cut in the middle
        if not found.messages and not found.channels:
            raise SessionError(f"{path} has nothing readable: {exc}") from exc
    return found


def _recount(found: _Salvage, frames: int) -> SessionBook:
    """The session's counts, gaps and resets again, from the envelopes' sequence numbers
    (a stream of every n-th camera field shows no gaps of its own: it is not recounted)."""
    topics = [c.topic for c in found.channels.values() if not c.topic.startswith(
        ENVELOPE_PREFIX) and "/" in c.topic]
    book = SessionBook(Keys(topics[0].split("/", 1)[0]) if topics else Keys(), frames=frames)
    for message in found.messages:
        channel = found.channels.get(message.channel_id)
        if channel is None:
            continue
        if not channel.topic.startswith(ENVELOPE_PREFIX):
            book.counts[channel.topic] += 1
            continue
        key = channel.topic[len(ENVELOPE_PREFIX):]
        if book.is_field(key) and frames != 1:
            continue
        try:
            batch = msgspec.json.decode(message.data, type=EnvelopeBatch)
        except (msgspec.DecodeError, msgspec.ValidationError):
            continue
        for envelope in batch.envelopes:
            if envelope.sender_seq is not None:
                book.count_sequence(key, envelope.sender_seq)
    return book


def _ended_summary(path: Path) -> SessionInfo | None:
    """The summary beside a session, if the recorder wrote how it ended."""
    try:
        info = msgspec.json.decode(summary_path(path).read_bytes(), type=SessionInfo)
    except (OSError, msgspec.DecodeError, msgspec.ValidationError):
        return None
    return info if info.state not in ("recording", "truncated") else None


def repair(path: Path) -> tuple[Path, SessionInfo]:
    """Rewrite a session whose recorder died (or whose disk filled): everything a stream
    reader can still read, a proper summary and index, the counts, gaps and resets counted
    again from the envelopes, and the outcome `truncated` (the reason it ended, where the
    recorder wrote one, is kept). The original is kept beside it as `<name>.mcap.truncated`.

    The repaired copy is written beside the original first and swapped in only when it is
    whole: when the disk cannot take it, SessionError says so and nothing changes. A
    repair that an older fixlab left half done (an unreadable `.mcap` beside its
    `.truncated`) is done again from the `.truncated` original."""
    original = path.with_suffix(".mcap.truncated")
    source = path
    if original.exists():
        if _readable(path):
            raise SessionError(f"{original} exists already: this session was repaired before")
        source = original
    found = _salvage(source)
    names = {m.name for m in found.metadata}
    if SESSION_METADATA not in names:
        raise SessionError(f"{source} is not a fixlab session (no session metadata)")
    session = next(m for m in found.metadata if m.name == SESSION_METADATA).metadata
    ended = next((m.metadata for m in found.metadata if m.name == OUTCOME_METADATA), {})
    frames = int(session.get("frames", "0"))
    book = _recount(found, frames)
    tallies = book.tallies()
    # How the recorder ended it, where it could say so: in the file, or (a full disk) only
    # in the summary it had reserved. Its own gap count also knows what it dropped itself.
    said = _ended_summary(path)
    why = ended.get("reason") or (said.reason if said else "")
    if ended.get("gaps"):
        tallies["gaps"] = {str(k): int(v) for k, v in json.loads(ended["gaps"]).items()}
    elif said is not None and said.gaps:
        tallies["gaps"] = dict(said.gaps)
    times = [m.log_time for m in found.messages]
    duration = (max(times) - min(times)) / 1e9 if times else 0.0
    kept = f"repaired from {original.name}: {len(found.messages)} records kept"
    why = why or "the recorder stopped without closing the session"
    reason = f"{why}; {kept}"
    info = SessionInfo(name=session.get("name", path.stem), path=str(path),
                       experiment=json.loads(session.get("experiment", "{}")),
                       started_at=session.get("started_at", ""), state="truncated",
                       duration_s=duration, reason=reason, frames=frames,
                       message_counts=tallies["message_counts"], gaps=tallies["gaps"],
                       seq_resets=tallies["seq_resets"])
    needed = source.stat().st_size + SUMMARY_RESERVE_BYTES
    free = shutil.disk_usage(path.parent).free
    if free < needed:
        raise SessionError(f"cannot repair {path.name}: the disk holding {path.parent} has "
                           f"{free / 1e6:.1f} MB free and the repaired copy needs about "
                           f"{needed / 1e6:.1f} MB; nothing was changed (free some space and "
                           "run `fixlab repair` again)")
    partial = path.with_suffix(".mcap.repairing")
    try:
        _write_repaired(partial, found, info)
        write_summary(partial, info)  # beside the copy: <name>.json is not touched yet
    except OSError as exc:
        partial.unlink(missing_ok=True)
        summary_path(partial).unlink(missing_ok=True)
        raise SessionError(f"cannot repair {path.name}: writing the repaired copy failed "
                           f"({describe_os_error(exc)}); nothing was changed") from exc
    if source == path:
        path.rename(original)
    partial.replace(path)
    summary_path(partial).replace(summary_path(path))
    return path, info


def _write_repaired(out_path: Path, found: _Salvage, info: SessionInfo) -> None:
    with open(out_path, "wb") as out:
        writer = Writer(out, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="fixlab repair")
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data)
                      for sid, s in found.schemas.items()}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                    schema_ids.get(c.schema_id, 0), c.metadata)
                       for cid, c in found.channels.items()}
        for m in found.metadata:
            if m.name != OUTCOME_METADATA:
                writer.add_metadata(m.name, dict(m.metadata))
        for message in found.messages:
            if message.channel_id in channel_ids:
                writer.add_message(channel_ids[message.channel_id], message.log_time,
                                   bytes(message.data), message.publish_time, message.sequence)
        writer.add_metadata(OUTCOME_METADATA, _outcome_metadata(info))
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
