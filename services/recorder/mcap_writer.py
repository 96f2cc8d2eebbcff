"""An MCAP writer for the recorder's hot path: the file mcap.writer.Writer writes with the
recorder's settings (zstd chunks, every index, schemas and channels repeated in the
summary, statistics, summary offsets, a summary CRC), byte for byte, with a message costing
one struct.pack into the chunk instead of ~20 Python calls and a Message object.

mcap's Writer builds every message record field by field through a BytesIO and updates its
statistics per message; at ~2000 messages per lab-second that was most of the recorder's
cost. Here a message is its header packed once onto a bytearray and an entry in its
channel's index; the chunk's time range, the statistics and the message indexes are worked
out when the chunk is finished. Every other record is mcap's own (mcap.records).
tests/services/test_mcap_writer.py holds the files to mcap's, byte for byte.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from typing import IO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

# A Message record's opcode, length, then channel id, sequence, log and publish time.
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS_BYTES = 2 + 4 + 8 + 8
_MESSAGE_INDEX = struct.Struct("<BQHI")  # opcode, length, channel id, entries' length
_INDEX_ENTRY = struct.Struct("<QQ")  # a message's log time and offset in its chunk


class McapWriter:
    """Writes one MCAP file to `stream` (not closed here), as
    `mcap.writer.Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)`
    does, with the same methods for what the recorder uses. A chunk is finished when it
    grows past `chunk_size` bytes, on flush() and on finish(). Chunks are compressed at
    zstd's `zstd_level` (mcap's is zstd's default, 3: the same bytes; another level gives
    the same records in other compressed bytes)."""

    def __init__(self, stream: IO[bytes], chunk_size: int, zstd_level: int = 3) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self._records = RecordBuilder()  # records outside chunks, on their way to the stream
        self._chunk = bytearray()  # the chunk in progress: its schemas, channels, messages
        # Per channel, in the order of its first message in the chunk, its message index's
        # entries as the file has them (16 bytes a message, not two ints and a tuple).
        self._index: dict[int, bytearray] = {}
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        # Statistics, brought up to date as each chunk is finished.
        self._message_counts: dict[int, int] = {}  # in the order of each channel's first
        self._message_count = 0
        self._start_ns = 0
        self._end_ns = 0
        self._metadata_count = 0

    def start(self, profile: str = "", library: str = "") -> None:
        self._stream.write(MCAP0_MAGIC)
        Header(profile, library).write(self._records)
        self._write_records()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas[schema.id] = schema
        self._add_to_chunk(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata or {}))
        self._channels[channel.id] = channel
        self._add_to_chunk(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        chunk = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = bytearray()
        index += _INDEX_ENTRY.pack(log_time, len(chunk))
        chunk += _MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_FIELDS_BYTES + len(data), channel_id,
                               sequence, log_time, publish_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self._finish_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, written to the stream now (the chunk in progress goes on)."""
        self._write_records()
        offset = self._stream.tell()
        self._metadata_count += 1
        Metadata(name=name, metadata=data).write(self._records)
        self._metadata_indexes.append(MetadataIndex(offset=offset,
                                                    length=self._records.count, name=name))
        self._write_records()

    def flush(self) -> None:
        """Finish the chunk in progress (if it holds a message) and flush the stream."""
        self._finish_chunk()
        self._write_records()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end, the summary and the footer (as mcap writes them)."""
        self._finish_chunk()
        DataEnd(0).write(self._records)
        self._write_records()
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Sequence[McapRecord]) -> None:
            start = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=summary.count - start))

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [Statistics(
            attachment_count=0, channel_count=len(self._channels),
            channel_message_counts=self._message_counts,
            chunk_count=len(self._chunk_indexes), message_count=self._message_count,
            message_end_time=self._end_ns, message_start_time=self._start_ns,
            metadata_count=self._metadata_count, schema_count=len(self._schemas))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])  # (none: mcap writes the empty group's offset too)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                     offset_start), zlib.crc32(data))
        self._stream.write(data)
        Footer(summary_start=summary_start, summary_offset_start=offset_start,
               summary_crc=crc).write(self._records)
        self._write_records()
        self._stream.write(MCAP0_MAGIC)

    def _add_to_chunk(self, record: Schema | Channel) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self._chunk += builder.end()
        if len(self._chunk) > self._chunk_size:
            self._finish_chunk()

    def _write_records(self) -> None:
        self._stream.write(self._records.end())

    def _finish_chunk(self) -> None:
        """Compress the chunk in progress, write it and its message indexes, and count its
        messages in the statistics. A chunk without messages is kept going (mcap's rule)."""
        index = self._index
        if not index:
            return
        chunk = self._chunk
        times = [np.frombuffer(entries, dtype="<u8")[0::2] for entries in index.values()]
        start_ns = int(min(t.min() for t in times))
        end_ns = int(max(t.max() for t in times))
        compressed = self._zstd.compress(chunk)
        record = Chunk(compression="zstd", data=compressed, message_start_time=start_ns,
                       message_end_time=end_ns, uncompressed_crc=zlib.crc32(chunk),
                       uncompressed_size=len(chunk))
        self._write_records()
        chunk_offset = self._stream.tell()
        record.write(self._records)
        chunk_length = self._records.count
        self._write_records()
        index_offset = self._stream.tell()
        offsets: dict[int, int] = {}
        parts: list[bytes | bytearray] = []
        at = index_offset
        for channel_id, entries in index.items():
            offsets[channel_id] = at
            parts.append(_MESSAGE_INDEX.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(entries),
                                             channel_id, len(entries)))
            parts.append(entries)
            at += _MESSAGE_INDEX.size + len(entries)
        indexes = b"".join(parts)
        self._stream.write(indexes)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start_ns, message_end_time=end_ns,
            chunk_start_offset=chunk_offset, chunk_length=chunk_length,
            message_index_offsets=offsets, message_index_length=len(indexes),
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(chunk)))
        # mcap's statistics: the first message's time, then the least and the greatest.
        self._start_ns = start_ns if not self._message_count else min(self._start_ns, start_ns)
        self._end_ns = max(self._end_ns, end_ns)
        for channel_id, entries in index.items():
            n = len(entries) // _INDEX_ENTRY.size
            self._message_counts[channel_id] = self._message_counts.get(channel_id, 0) + n
            self._message_count += n
        self._chunk = bytearray()
        self._index = {}
