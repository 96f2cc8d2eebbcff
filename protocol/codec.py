"""The one codec: messages are JSON objects on the wire, decoded with validation."""

from __future__ import annotations

import json
from typing import Any, TypeVar, cast

import msgspec

T = TypeVar("T")

_ENCODER = msgspec.json.Encoder()
# One decoder per type: building the type's decoder on every call took half the decode's time.
_DECODERS: dict[Any, msgspec.json.Decoder[Any]] = {}


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""


def encode(message: msgspec.Struct) -> bytes:
    """Serialize a message to its JSON bytes."""
    return _ENCODER.encode(message)


def decode(payload: bytes | bytearray | memoryview, message_type: type[T]) -> T:
    """Parse and validate JSON bytes as `message_type`; raise DecodeError with the reason."""
    try:
        decoder = _DECODERS.get(message_type)
        if decoder is None:
            decoder = _DECODERS[message_type] = msgspec.json.Decoder(message_type)
        return cast(T, decoder.decode(payload))
    except msgspec.DecodeError as exc:  # ValidationError is a subclass
        raise DecodeError(f"bad {message_type.__name__} payload: {exc}") from exc


def to_builtins(message: msgspec.Struct) -> dict[str, Any]:
    """A message as plain dicts, lists and numbers (for printing and reports)."""
    result = msgspec.to_builtins(message)
    assert isinstance(result, dict)
    return result


def json_schema(message_type: type[msgspec.Struct]) -> dict[str, Any]:
    """The JSON Schema of a message type, self-contained (definitions inlined under $defs)."""
    schema = msgspec.json.schema(message_type)
    # Round-trip through json so the result holds only JSON types.
    result = json.loads(json.dumps(schema))
    assert isinstance(result, dict)
    return result
