"""Sessions on disk: one MCAP file per session, and a JSON summary beside it.

Each Zenoh key is an MCAP channel (its topic is the key) whose messages are the payloads
byte for byte: JSON messages carry the JSON Schema of their protocol type (message encoding
`json`, schema encoding `jsonschema`, which Foxglove reads); camera fields are raw mono8
bytes (encoding `fixlab.mono8`). Beside every channel, `fixlab-recorder/envelope/<key>`
holds a RecordEnvelope per message, in the same order, batched (EnvelopeBatch: one record
per channel each time a chunk goes to disk, so recording costs one MCAP record per message,
not two): the
sender's stamp and sequence number, the recorder's receive time, Zenoh's HLC timestamp and
the attachment. MCAP log_time is the recorder's receive time, publish_time the sender's
stamp (both ns on their own clocks), sequence the sender's sequence number.

Metadata records: `fixlab.session` (name, experiment, start, frames, protocol version),
`fixlab.config.<service>` (each service's configuration), `fixlab.outcome` (how it ended).
The writer finishes a chunk at least every second, so a recorder killed mid-session leaves
a file whose data up to the last chunk a stream reader can read; `repair` rewrites it whole.

The summary JSON is written when the session opens, padded to SUMMARY_RESERVE_BYTES, and
rewritten in place when it ends: a session that ends because the disk is full still says so
in its summary (rewriting allocated bytes needs no free space).
"""

from __future__ import annotations

import base64
import collections
import errno
import json
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import msgspec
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
    EnvelopeBatch,
    RecordEnvelope,
    SessionInfo,
)
from services.recorder.core import SessionBook, sender_stamp, session_name

ENVELOPE_PREFIX = "fixlab-recorder/envelope/"
FIELD_ENCODING = "fixlab.mono8"
CHUNK_BYTES = 4 * 1024 * 1024
MAX_BATCH = 2000  # envelopes held before a batch is written anyway
PROFILE = "fixlab"
SUMMARY_RESERVE_BYTES = 16 * 1024  # a SessionInfo is a few kB


class SessionError(ValueError):
    """A session that does not exist, or a file that is not a readable fixlab session."""


def describe_os_error(exc: BaseException) -> str:
    """An OSError as a reason a person reads ("disk full" first when it is that)."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"disk full ({exc.strerror})"
    return (exc.strerror if isinstance(exc, OSError) and exc.strerror else None) or str(exc)


def sessions_dir(default_home: Path) -> Path:
    """$FIXLAB_SESSIONS_DIR, else <FIXLAB_HOME>/sessions."""
    return Path(os.environ.get("FIXLAB_SESSIONS_DIR", default_home / "sessions"))


class SessionWriter:
    """Writes one session. Never overwrites: the file is created exclusively."""

    def __init__(self, path: Path, keys: Keys, info: SessionInfo) -> None:
        self.path = path
        self.keys = keys
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(path, "xb")  # noqa: SIM115 (closed in close())
        try:  # the summary's room, taken now: it must be writable on a full disk later
            write_summary(path, info, reserve=SUMMARY_RESERVE_BYTES)
        except OSError:
            self._file.close()
            path.unlink(missing_ok=True)
            raise
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="fixlab")
        self._channels: dict[str, tuple[int, int]] = {}  # key -> (channel, envelope channel)
        self._schemas: dict[str, int] = {}
        self._writer.add_metadata("fixlab.session", {
            "name": info.name, "experiment": json.dumps(info.experiment),
            "started_at": info.started_at, "frames": str(info.frames),
            "protocol_version": str(PROTOCOL_VERSION)})
        envelope = json.dumps(json_schema(EnvelopeBatch)).encode()
        self._envelope_schema = self._writer.register_schema(
            "fixlab.EnvelopeBatch", "jsonschema", envelope)
        self._pending: dict[str, list[tuple[int, int, int, RecordEnvelope]]] = {}

    def add_config(self, service: str, config: dict[str, Any]) -> None:
        self._writer.add_metadata(f"fixlab.config.{service}",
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
                schema_id, encoding = 0, FIELD_ENCODING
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
        channel, _ = self._channel(key, payload)
        log_ns = max(0, int(envelope.received_s * 1e9))
        publish_ns = (max(0, int(envelope.sender_stamp_s * 1e9))
                      if envelope.sender_stamp_s is not None else log_ns)
        sequence = (envelope.sender_seq or 0) & 0xFFFFFFFF
        self._writer.add_message(channel, log_ns, payload, publish_ns, sequence)
        pending = self._pending.setdefault(key, [])
        pending.append((log_ns, publish_ns, sequence, envelope))
        if len(pending) >= MAX_BATCH:
            self._write_envelopes(key)

    def record(self, book: SessionBook, key: str, payload: bytes, attachment: bytes | None,
               received_s: float, hlc: str | None) -> None:
        """Record one message as it arrived, if the session keeps it (see SessionBook)."""
        # A camera field's stamp and sequence number are in its attachment.
        stamp, seq = sender_stamp((attachment or b"") if book.is_field(key) else payload)
        if not book.admit(key, seq):
            return
        self.write(key, payload, RecordEnvelope(
            received_s=received_s, hlc=hlc, sender_stamp_s=stamp, sender_seq=seq,
            attachment_b64=(base64.b64encode(attachment).decode()
                            if attachment is not None else None)))

    def _write_envelopes(self, key: str) -> None:
        pending = self._pending.pop(key, [])
        if pending:
            log_ns, publish_ns, sequence, _ = pending[0]
            batch = EnvelopeBatch(envelopes=[envelope for *_, envelope in pending])
            self._writer.add_message(self._channels[key][1], log_ns, encode(batch), publish_ns,
                                     sequence)

    def flush(self) -> None:
        """Finish the chunk in progress, envelopes included, and hand it to the OS (it
        survives a SIGKILL of the recorder)."""
        for key in list(self._pending):
            self._write_envelopes(key)
        self._writer.flush()

    def close(self, info: SessionInfo) -> SessionInfo:
        """Finish the file and write the summary; returns the session as it really ended
        (failed, with the first reason, when the file could not be finished). The summary
        is written whatever happened to the file."""
        failure: BaseException | None = None
        try:
            for key in list(self._pending):
                self._write_envelopes(key)
            self._writer.add_metadata("fixlab.outcome", _outcome_metadata(info))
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


def summary_path(path: Path) -> Path:
    return path.with_suffix(".json")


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


def list_sessions(folder: Path) -> list[SessionInfo]:
    """Every session in a folder; one whose recorder died before closing it is `unclosed`."""
    found = []
    for mcap_path in sorted(folder.glob("*.mcap")):
        summary = summary_path(mcap_path)
        if summary.exists():
            try:
                found.append(msgspec.json.decode(summary.read_bytes(), type=SessionInfo))
                continue
            except msgspec.DecodeError:
                pass
        found.append(SessionInfo(name=mcap_path.stem, path=str(mcap_path), experiment={},
                                 started_at="", state="unclosed",
                                 reason="the recorder did not close it: `fixlab repair` it"))
    # A summary still saying "recording" is one the recorder reserved and never rewrote.
    return [msgspec.structs.replace(
        s, state="unclosed", reason="the recorder did not close it: `fixlab repair` it")
        if s.state == "recording" else s for s in found]


def resolve(session: str, folder: Path) -> Path:
    """A session's file from its name or a path; SessionError if there is none."""
    candidates = [Path(session), folder / session, folder / f"{session}.mcap"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    names = ", ".join(p.stem for p in sorted(folder.glob("*.mcap"))[-5:]) or "none"
    raise SessionError(f"no session {session!r} (in {folder}; the newest: {names})")


@dataclass(frozen=True, slots=True)
class Recorded:
    """One recorded message with its envelope."""

    key: str
    payload: bytes
    log_time_ns: int
    envelope: RecordEnvelope

    @property
    def attachment(self) -> bytes | None:
        b64 = self.envelope.attachment_b64
        return base64.b64decode(b64) if b64 is not None else None


@dataclass
class SessionFile:
    """A session read back: its metadata and its messages in log-time order."""

    path: Path
    metadata: dict[str, dict[str, str]]
    messages: list[Recorded]

    @property
    def experiment(self) -> dict[str, str]:
        result: dict[str, str] = json.loads(self.metadata.get("fixlab.session", {}).get(
            "experiment", "{}"))
        return result

    def on(self, key: str) -> list[Recorded]:
        return [m for m in self.messages if m.key == key]


def read_session(path: Path) -> SessionFile:
    """Read a whole session (SessionError if it is not a readable fixlab session)."""
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            header = reader.get_header()
            if header.profile != PROFILE:
                raise SessionError(f"{path} is an MCAP file but not a fixlab session "
                                   f"(profile {header.profile!r})")
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            version = metadata.get("fixlab.session", {}).get("protocol_version")
            if version != str(PROTOCOL_VERSION):
                raise SessionError(f"{path} was recorded with protocol version {version}; this "
                                   f"fixlab reads version {PROTOCOL_VERSION}")
            return SessionFile(path, metadata, _pair(
                (channel.topic, message) for _, channel, message in reader.iter_messages(
                    log_time_order=False)))
    except (McapError, OSError, ValueError, KeyError, AssertionError) as exc:
        if isinstance(exc, SessionError):
            raise
        raise SessionError(f"cannot read {path}: {exc} (if the recorder died, try "
                           "`fixlab repair`)") from exc


def _pair(stream: Iterator[tuple[str, Message]]) -> list[Recorded]:
    """Messages matched with their envelopes (a batch follows the messages it describes)."""
    pending: dict[str, collections.deque[tuple[bytes, int]]] = {}
    out = []
    for topic, message in stream:
        if topic.startswith(ENVELOPE_PREFIX):
            key = topic[len(ENVELOPE_PREFIX):]
            queue = pending.get(key, collections.deque())
            batch = msgspec.json.decode(message.data, type=EnvelopeBatch)
            for envelope in batch.envelopes:
                if not queue:
                    break  # its message was lost with a truncated chunk
                payload, log_ns = queue.popleft()
                out.append(Recorded(key, payload, log_ns, envelope))
        else:
            pending.setdefault(topic, collections.deque()).append(
                (bytes(message.data), message.log_time))
    out.sort(key=lambda m: m.log_time_ns)
    return out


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
    if "fixlab.session" not in names:
        raise SessionError(f"{source} is not a fixlab session (no session metadata)")
    session = next(m for m in found.metadata if m.name == "fixlab.session").metadata
    ended = next((m.metadata for m in found.metadata if m.name == "fixlab.outcome"), {})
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
            if m.name != "fixlab.outcome":
                writer.add_metadata(m.name, dict(m.metadata))
        for message in found.messages:
            if message.channel_id in channel_ids:
                writer.add_message(channel_ids[message.channel_id], message.log_time,
                                   bytes(message.data), message.publish_time, message.sequence)
        writer.add_metadata("fixlab.outcome", _outcome_metadata(info))
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
