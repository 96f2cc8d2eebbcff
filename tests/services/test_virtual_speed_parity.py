"""The virtual runner's fast paths write what the plain ones do."""

from __future__ import annotations

import io
import random

from mcap.writer import CompressionType, Writer

from services.recorder.store import _MessageAdder


def _file(fast: bool, messages: list[tuple[int, int, bytes, int, int]]) -> bytes:
    out = io.BytesIO()
    writer = Writer(out, chunk_size=4096, compression=CompressionType.ZSTD)
    writer.start(profile="fixlab", library="fixlab")
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channels = [writer.register_channel(f"k/{i}", "json", schema) for i in range(3)]
    adder = _MessageAdder(writer)
    assert adder.fast  # the mcap this project installs: its state is the one the adder knows
    for channel, log_ns, data, publish_ns, sequence in messages:
        add = adder.add if fast else writer.add_message
        add(channels[channel], log_ns, data, publish_ns, sequence)
    writer.finish()
    return out.getvalue()


def test_message_adder_writes_the_writers_bytes() -> None:
    rng = random.Random(7)
    messages = []
    for i in range(3000):  # many chunks; log times out of order now and then
        log_ns = 10**12 + 1_000_000 * i + rng.choice([0, 0, 0, -3_000_000])
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
        messages.append((rng.randrange(3), log_ns, data, log_ns + 5, i & 0xFFFFFFFF))
    assert _file(True, messages) == _file(False, messages)
