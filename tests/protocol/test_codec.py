import math

import jsonschema
import msgspec
import pytest

from protocol.codec import DecodeError, decode, encode, json_schema, to_builtins
from protocol.messages import (
    REPLY_TYPES,
    STREAM_TYPES,
    BoundsReply,
    FixationModel,
    HeadRecord,
    TargetPose,
    TruthSample,
    VisionError,
)

EXAMPLES: list[msgspec.Struct] = [
    TruthSample(stamp_s=1.5, seq=3, target_deg=2.0, pan_deg=1.9),
    HeadRecord(stamp_s=2.0, seq=4, pan_deg=0.5, visual_error_deg=-0.1, visual_error_age_s=0.05,
               increment_deg=-0.02, tracking=True),
    VisionError(stamp_s=2.5, seq=5, visual_error_deg=0.2, score=0.97, lost=False,
                exposure_s=2.45, processing_s=0.0004, field_seq=10, focal_mm=24.5,
                u_px=312.5),
    TargetPose(stamp_s=3.0, seq=6, target_deg=4.0, radius_m=1.34),
    BoundsReply(stamp_s=1.0, seq=0, motion="sinusoid", focal_mm=24.5, fov_deg=14.9, margin=1.0,
                limit_deg=7.45, model=FixationModel(), freq_hz=1.0, gain=1.1, phase_deg=-38.9,
                error_per_amplitude=0.7, max_amplitude_deg=10.6),
]


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_and_schema(message: msgspec.Struct) -> None:
    payload = encode(message)
    assert decode(payload, type(message)) == message
    schema = json_schema(type(message))
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(msgspec.json.decode(payload), schema)


def test_every_message_carries_stamp_and_seq() -> None:
    for message_type in [*STREAM_TYPES.values(), *REPLY_TYPES.values()]:
        fields = set(message_type.__struct_fields__)
        assert {"stamp_s", "seq"} <= fields, message_type


@pytest.mark.parametrize("payload", [
    b"", b"not json", b"[1, 2]", b'{"stamp_s": 1.0}',
    b'{"stamp_s": "x", "seq": 1, "target_deg": 1, "pan_deg": 2}',
    b'{"stamp_s": 1, "seq": 1, "target_deg": 1, "pan_deg": 2, "typo_deg": 3}',
])
def test_malformed_payloads_raise_decode_error(payload: bytes) -> None:
    with pytest.raises(DecodeError, match="TruthSample"):
        decode(payload, TruthSample)


def test_builtins_are_plain_json_values() -> None:
    data = to_builtins(EXAMPLES[0])
    assert data == {"stamp_s": 1.5, "seq": 3, "target_deg": 2.0, "pan_deg": 1.9, "radius_m": 0.0}
    assert not any(isinstance(v, float) and math.isnan(v) for v in data.values())
