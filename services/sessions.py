"""Reading sessions: what a recorded MCAP file holds, for the offline tools.

The format (written by services/recorder/store.py): each Zenoh key is an MCAP channel whose
topic is the key. JSON messages are the payloads byte for byte, with their protocol type's
JSON Schema (`jsonschema`); camera fields are Foxglove's well-known `foxglove.RawImage`
(protobuf, mono8; the payload's bytes are its `data`). Beside every channel,
`fixlab-recorder/envelope/<key>` holds the RecordEnvelopes of its messages, batched, in the
same order: the sender's stamp and sequence number, the recorder's receive time, Zenoh's
HLC timestamp and the attachment (a camera field's metadata). MCAP log_time and
publish_time are on the Unix epoch: Zenoh's HLC timestamp of the sample (the router stamps
every sample it forwards), or where a sample has none (the virtual runner, a local
sample) the recorder's time since the session began, counted from the session's start on
the epoch. The services' own stamps stay as they were, in the payloads and envelopes.

Format 1 (sessions recorded before format 2) had camera fields as raw bytes
(`fixlab.mono8`, no schema) and log_time on the recorder's own clock; it reads the same.

This module needs neither Zenoh nor SAPIEN: identification and `fixlab analyze` read
sessions through it alone.
"""

from __future__ import annotations

import base64
import collections
import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader

from protocol import PROTOCOL_VERSION
from protocol.codec import DecodeError, decode
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import (
    EnvelopeBatch,
    HeadRecord,
    MotionPlan,
    MotionStatus,
    RecordEnvelope,
    SessionInfo,
    SessionTiming,
    TruthSample,
)

PROFILE = "fixlab"
FORMAT_VERSION = 2  # the session format this fixlab writes
READABLE_FORMATS = (1, 2)
ENVELOPE_PREFIX = "fixlab-recorder/envelope/"
RAW_IMAGE_SCHEMA = "foxglove.RawImage"  # format 2's camera fields (protobuf)
FIELD_ENCODING = "fixlab.mono8"  # format 1's camera fields: raw bytes, no schema
# Metadata records: the session (name, experiment, start, frames, versions), each service's
# configuration (`fixlab.config.<service>`, {"json": ...}), and how it ended.
SESSION_METADATA = "fixlab.session"
CONFIG_METADATA = "fixlab.config."
OUTCOME_METADATA = "fixlab.outcome"
# The timing the run's motion really had ({"json": SessionTiming}), written at close.
TIMING_METADATA = "fixlab.timing"


class SessionError(ValueError):
    """A session that does not exist, or a file that is not a readable fixlab session."""


def hlc_epoch_ns(hlc: str | None) -> int | None:
    """A Zenoh HLC timestamp (`str(sample.timestamp)`: an NTP64 time since the Unix epoch,
    32 bits of seconds and 32 of fraction, then `/` and the clock's id) in ns since the
    epoch; None when there is none or it is not one."""
    if not hlc:
        return None
    try:
        ntp64 = int(hlc.split("/", 1)[0])
    except ValueError:
        return None
    if not 0 <= ntp64 < 1 << 64:
        return None
    return (ntp64 >> 32) * 1_000_000_000 + ((ntp64 & 0xFFFFFFFF) * 1_000_000_000 >> 32)


def sessions_dir(default_home: Path) -> Path:
    """Where this machine's sessions are: $FIXLAB_SESSIONS_DIR, else <FIXLAB_HOME>/sessions
    (compose's recorder writes into the bind mount ./sessions: README, "Sessions")."""
    return Path(os.environ.get("FIXLAB_SESSIONS_DIR", default_home / "sessions"))


def openable_path(recorded: str, *folders: Path) -> str:
    """A session's path as this machine opens it: the recorder's path where that is a file
    here (the recorder runs on this machine), else the same file name in the first of
    `folders` that holds it (a bind mount, a fetched copy), else the recorder's path as it
    was (`fixlab sessions --fetch NAME` brings it here)."""
    if Path(recorded).is_file():
        return recorded
    name = Path(recorded).name
    for folder in folders:
        if (folder / name).is_file():
            return str(folder / name)
    return recorded


def summary_path(path: Path) -> Path:
    """The session's summary JSON, beside its MCAP file."""
    return path.with_suffix(".json")


UNCLOSED = "the recorder did not close it: `fixlab repair` it"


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
                                 started_at="", state="unclosed", reason=UNCLOSED))
    # A summary still saying "recording" is one the recorder reserved and never rewrote.
    return [msgspec.structs.replace(s, state="unclosed", reason=UNCLOSED)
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
    """One recorded message with its envelope: `payload` is what was published (a camera
    field's raw mono8 bytes, whatever the format stored them as)."""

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
        result: dict[str, str] = json.loads(self.metadata.get(SESSION_METADATA, {}).get(
            "experiment", "{}"))
        return result

    @property
    def format_version(self) -> int:
        return int(self.metadata.get(SESSION_METADATA, {}).get("format_version", "1"))

    @property
    def timing(self) -> SessionTiming | None:
        """The timing the run's motion had (None: an older session, or no run's client)."""
        entry = self.metadata.get(TIMING_METADATA)
        if entry is None:
            return None
        try:
            return decode(entry.get("json", "").encode(), SessionTiming)
        except DecodeError:
            return None

    @property
    def outcome(self) -> SessionInfo:
        """How the session says it ended (its fixlab.outcome record, written as the
        recorder closed it): "unclosed" when it has none (its recorder never closed it)."""
        session = self.metadata.get(SESSION_METADATA, {})
        ended = self.metadata.get(OUTCOME_METADATA, {})

        def tally(name: str) -> dict[str, int]:
            return {str(k): int(v) for k, v in json.loads(ended.get(name, "{}")).items()}

        return SessionInfo(name=session.get("name", self.path.stem), path=str(self.path),
                           experiment=self.experiment, started_at=session.get("started_at", ""),
                           state=ended.get("state", "unclosed"), reason=ended.get("reason", ""),
                           duration_s=float(ended.get("duration_s", "0")),
                           message_counts=tally("message_counts"), gaps=tally("gaps"),
                           seq_resets=tally("seq_resets"),
                           frames=int(session.get("frames", "0")))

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
            session = metadata.get(SESSION_METADATA, {})
            version = session.get("protocol_version")
            if version != str(PROTOCOL_VERSION):
                raise SessionError(f"{path} was recorded with protocol version {version}; this "
                                   f"fixlab reads version {PROTOCOL_VERSION}")
            form = session.get("format_version", "1")
            if form not in {str(v) for v in READABLE_FORMATS}:
                raise SessionError(f"{path} is in session format {form}; this fixlab reads "
                                   f"formats {', '.join(map(str, READABLE_FORMATS))}")
            return SessionFile(path, metadata, _pair(_messages_in_file_order(reader, stream)))
    except (McapError, OSError, ValueError, KeyError, AssertionError) as exc:
        if isinstance(exc, SessionError):
            raise
        raise SessionError(f"cannot read {path}: {exc} (if the recorder died, try "
                           "`fixlab repair`)") from exc


# MCAP's record framing (opcode u8, length u64) and a Message record's fixed fields (channel
# u16, sequence u32, log_time u64, publish_time u64): https://mcap.dev/spec
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_OP_MESSAGE, _OP_CHUNK = 0x05, 0x06


def _messages_in_file_order(reader: McapReader, stream: Any
                            ) -> Iterator[tuple[str, bool, int, bytes]]:
    """(topic, is a RawImage, log_time_ns, data) of every message, in file order. The
    recorder's sessions (zstd chunks, a summary) are parsed chunk by chunk here: mcap's
    reader makes a Python object of every record, ~30 us a message, 7 s a Table 1 session
    (the report and identification read every session whole). Other files, or one without
    a summary (a repaired one has it), go through mcap's reader."""
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes or any(
            c.compression not in ("zstd", "") for c in summary.chunk_indexes):
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            yield (channel.topic, schema is not None and schema.name == RAW_IMAGE_SCHEMA,
                   message.log_time, bytes(message.data))
        return
    channels = {i: (c.topic, c.schema_id in summary.schemas
                    and summary.schemas[c.schema_id].name == RAW_IMAGE_SCHEMA)
                for i, c in summary.channels.items()}
    decompressor = zstandard.ZstdDecompressor()
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        stream.seek(index.chunk_start_offset)
        chunk = stream.read(index.chunk_length)
        opcode, _ = _RECORD.unpack_from(chunk, 0)
        if opcode != _OP_CHUNK:
            raise McapError(f"no chunk at offset {index.chunk_start_offset}")
        # Chunk: start u64, end u64, uncompressed size u64, crc u32, compression, records.
        size, = struct.unpack_from("<Q", chunk, 9 + 16)
        name_len, = struct.unpack_from("<I", chunk, 9 + 28)
        at = 9 + 32 + name_len
        records_len, = struct.unpack_from("<Q", chunk, at)
        records = chunk[at + 8:at + 8 + records_len]
        if index.compression == "zstd":
            records = decompressor.decompress(records, max_output_size=size)
        view = memoryview(records)
        offset, end = 0, len(records)
        while offset < end:
            opcode, length = _RECORD.unpack_from(records, offset)
            body = offset + 9
            if opcode == _OP_MESSAGE:
                channel_id, _, log_time, _ = _MESSAGE.unpack_from(records, body)
                topic, image = channels[channel_id]
                yield topic, image, log_time, bytes(view[body + 22:body + length])
            offset = body + length


def _pair(stream: Iterator[tuple[str, bool, int, bytes]]) -> list[Recorded]:
    """Messages matched with their envelopes (a batch follows the messages it describes)."""
    pending: dict[str, collections.deque[tuple[bytes, int]]] = {}
    out = []
    for topic, image, log_time, data in stream:
        if topic.startswith(ENVELOPE_PREFIX):
            key = topic[len(ENVELOPE_PREFIX):]
            queue = pending.get(key, collections.deque())
            batch = msgspec.json.decode(data, type=EnvelopeBatch)
            for envelope in batch.envelopes:
                if not queue:
                    break  # its message was lost with a truncated chunk
                payload, log_ns = queue.popleft()
                out.append(Recorded(key, payload, log_ns, envelope))
        else:
            payload = raw_image_data(data) if image else data
            pending.setdefault(topic, collections.deque()).append((payload, log_time))
    out.sort(key=lambda m: m.log_time_ns)
    return out


def raw_image_data(encoded: bytes) -> bytes:
    """The pixels (`data`, field 6) of a protobuf `foxglove.RawImage`. Walks the wire format
    (varints, fixed32/64 and length-delimited fields) so that reading needs no protobuf
    library; ValueError on a malformed message."""
    view = memoryview(encoded)
    i, n = 0, len(view)

    def varint() -> int:
        nonlocal i
        value, shift = 0, 0
        while True:
            if i >= n or shift > 63:
                raise ValueError("RawImage: a varint runs past the message")
            byte = view[i]
            i += 1
            value |= (byte & 0x7F) << shift
            if not byte & 0x80:
                return value
            shift += 7

    while i < n:
        tag = varint()
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            varint()
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            size = varint()
            if i + size > n:
                raise ValueError("RawImage: a field runs past the message")
            if number == 6:
                return bytes(view[i:i + size])
            i += size
        else:
            raise ValueError(f"RawImage: wire type {wire} is not protobuf's")
    return b""  # no data field: an empty image (protobuf omits empty bytes)


# --- one run's streams ----------------------------------------------------------------------


@dataclass
class Stream:
    """Samples of one stream with their receive times (a live client's monotonic clock, or
    the recorder's clock in a session)."""

    stamps: list[float] = field(default_factory=list)
    received: list[float] = field(default_factory=list)
    values: list[tuple[Any, ...]] = field(default_factory=list)

    def add_received(self, stamp: float, received: float, *values: Any) -> None:
        self.received.append(received)
        self.stamps.append(stamp)
        self.values.append(values)

    def clock_offset_s(self) -> float:
        """Sender's clock minus the receiver's (the smallest difference: least delayed)."""
        return float(np.min(np.array(self.stamps) - np.array(self.received)))

    def columns(self) -> list[np.ndarray]:
        return [np.array(c) for c in zip(*self.values, strict=True)] if self.values else []


@dataclass(frozen=True)
class SessionStreams:
    """What a recorded session holds of one run: its plan, when it started (recorder
    clock), the ground truth and the head's record (stamps on their senders' clocks, with
    the recorder's receive times), and the focal length."""

    recorded: SessionFile
    plan: MotionPlan
    started_s: float
    truth: Stream
    record: Stream
    focal_mm: float

    def windows(self) -> tuple[tuple[float, float], tuple[float, float],
                               list[tuple[float, float]]]:
        """The experiment motion on the record's clock and on the truth's, and a ramp's
        constant-velocity stretches on the record's clock."""
        record_offset = self.record.clock_offset_s()
        truth_offset = self.truth.clock_offset_s() if self.truth.values else 0.0
        start, p = self.started_s, self.plan
        return ((start + p.motion_start_s + record_offset, start + p.motion_end_s + record_offset),
                (start + p.motion_start_s + truth_offset, start + p.motion_end_s + truth_offset),
                [(start + a + record_offset, start + b + record_offset) for a, b in p.cruise_s])


def session_streams(path: Path) -> SessionStreams:
    """Read one run's streams from its session (SessionError when it holds no run)."""
    recorded = read_session(path)
    keys = Keys(recorded_prefix(recorded))
    starts = [(m, decode(m.payload, MotionStatus)) for m in recorded.on(keys.target_status)]
    started = [(m, s) for m, s in starts if s.state == "started" and s.plan is not None]
    if not started:
        raise SessionError(f"{path}: no motion started in this session (no target/status "
                           "'started' with its plan)")
    message, status = started[0]
    assert status.plan is not None
    truth, record = Stream(), Stream()
    for m in recorded.on(keys.world_truth):
        t = decode(m.payload, TruthSample)
        truth.add_received(t.stamp_s, m.envelope.received_s, t.target_deg, t.pan_deg)
    for m in recorded.on(keys.head_record):
        r = decode(m.payload, HeadRecord)
        record.add_received(r.stamp_s, m.envelope.received_s, r.pan_deg, r.visual_error_deg,
                            r.tracking)
    if not record.values:
        raise SessionError(f"{path}: no head record in this session")
    focal_mm = float(recorded.experiment.get("focal_mm", "24.5"))
    return SessionStreams(recorded, status.plan, message.envelope.received_s, truth, record,
                          focal_mm)


def recorded_config(recorded: SessionFile, service: str) -> ServiceConfig | None:
    """A service's configuration as the session recorded it."""
    entry = recorded.metadata.get(f"{CONFIG_METADATA}{service}")
    return None if entry is None else record_config(entry["json"])


def record_config(record_json: str | bytes) -> ServiceConfig:
    """The configuration in a service's config record (its `config/<service>` answer, which
    a session keeps)."""
    return msgspec.convert(json.loads(record_json)["config"], ServiceConfig)


def record_details(record_json: str | bytes) -> dict[str, Any]:
    """What a service said of itself in its config record, beside its configuration."""
    details = json.loads(record_json).get("details", {})
    return details if isinstance(details, dict) else {}


def recorded_details(metadata: dict[str, dict[str, str]], service: str) -> dict[str, Any]:
    """What a service said of itself beside its configuration when the session opened (its
    config record's `details`: the renderer, the virtual timing, the head's law; empty when
    the session did not record it)."""
    entry = metadata.get(f"{CONFIG_METADATA}{service}")
    return record_details(entry["json"]) if entry else {}


def recorded_prefix(recorded: SessionFile) -> str:
    """The key prefix the session was recorded under (`fixlab` unless the lab was told
    otherwise)."""
    for m in recorded.messages:
        if "/" in m.key:
            return m.key.split("/", 1)[0]
    raise SessionError(f"{recorded.path} holds no messages")
