"""Benchmark the recorder's per-message write path: a session (Recording: its SessionWriter
and book) fed the lab's streams at their nominal rates (the payloads as the services encode
them), CPU time per message of Recording.write, as both engines' recorders call it, and of
closing the session. Prints figures; asserts nothing.

    .venv/bin/python bench/bench_record_path.py [--lab-s 30] [--hlc] [--repeat 3]

--hlc gives every sample a Zenoh HLC timestamp, as the live recorder has them (the virtual
runner's have none).
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from protocol.codec import encode  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from protocol.messages import (  # noqa: E402
    ArcSetpoint,
    EncoderSample,
    HeadRecord,
    Message,
    PanCommand,
    SessionInfo,
    TargetPose,
    TruthSample,
    VisionError,
)
from services.bus import Sample  # noqa: E402
from services.recorder.core import SessionBook  # noqa: E402
from services.recorder.recording import Recording  # noqa: E402
from services.recorder.store import SessionWriter  # noqa: E402

# (stream, rate in Hz) as the lab publishes them.
RATES_HZ = {"world/encoder": 565.0, "head/record": 565.0, "world/cmd/pan": 565.0,
            "world/cmd/arc": 250.0, "world/truth": 100.0, "vision/error": 59.94,
            "target/pose": 50.0}


def payload(stream: str, seq: int, t_s: float) -> bytes:
    """One message of `stream` as its service encodes it (values that vary like the lab's)."""
    x = 0.01 * seq + 1e-7 * seq * seq
    message: Message
    if stream == "world/encoder":
        message = EncoderSample(stamp_s=t_s, seq=seq, pan_deg=x)
    elif stream == "head/record":
        message = HeadRecord(stamp_s=1000.0 + t_s, seq=seq, pan_deg=x, visual_error_deg=x / 3,
                             visual_error_age_s=0.0159292, increment_deg=x / 7, tracking=True)
    elif stream == "world/cmd/pan":
        message = PanCommand(stamp_s=1000.0 + t_s, seq=seq, increment_deg=x / 7)
    elif stream == "world/cmd/arc":
        message = ArcSetpoint(stamp_s=42.0 + t_s, seq=seq, arc_deg=x, radius_m=1.34,
                              velocity_dps=x / 11)
    elif stream == "world/truth":
        message = TruthSample(stamp_s=t_s, seq=seq, target_deg=x, pan_deg=x / 2,
                              radius_m=1.3399999)
    elif stream == "vision/error":
        message = VisionError(stamp_s=t_s - 250.0, seq=seq, visual_error_deg=x / 3,
                              score=0.99140453, lost=False, exposure_s=t_s - 250.05,
                              processing_s=0.0004, field_seq=seq, focal_mm=24.5,
                              u_px=319.5 + x)
    else:
        message = TargetPose(stamp_s=42.0 + t_s, seq=seq, target_deg=x, radius_m=1.34)
    return encode(message)


def samples(keys: Keys, lab_s: float, hlc: bool) -> list[Sample]:
    """Every stream's messages over `lab_s`, in the order they are published."""
    out: list[tuple[float, str, bytes]] = []
    for stream, rate_hz in RATES_HZ.items():
        for seq in range(int(lab_s * rate_hz)):
            t_s = seq / rate_hz
            out.append((t_s, f"{keys.prefix}/{stream}", payload(stream, seq, t_s)))
    out.sort(key=lambda s: s[0])
    epoch_ntp64 = 1_700_000_000 << 32
    return [Sample(key, data, None,
                   f"{epoch_ntp64 + int(t_s * 2**32)}/7c3a9e01d2f54b6c8a1e3f5d7b9c0a2e" if hlc
                   else None, 7.0 + t_s) for t_s, key, data in out]


def run(folder: Path, keys: Keys, stream: list[Sample], name: str) -> tuple[float, float]:
    """CPU seconds of recording `stream` into a new session, and of closing it."""
    info = SessionInfo(name=name, path=str(folder / f"{name}.mcap"), experiment={},
                       started_at="2026-01-01T00:00:00Z", state="recording")
    session = Recording(SessionWriter(folder / f"{name}.mcap", keys, info), info,
                        SessionBook(keys), 0.0, None)
    log = logging.getLogger("bench")
    write = session.write
    t0 = time.process_time()
    for sample in stream:
        write(sample, log)
    t1 = time.process_time()
    session.close("completed", "", 30.0, None, log)
    return t1 - t0, time.process_time() - t1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lab-s", type=float, default=30.0)
    parser.add_argument("--hlc", action="store_true")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    keys = Keys()
    stream = samples(keys, args.lab_s, args.hlc)
    per_lab_s = len(stream) / args.lab_s
    print(f"{len(stream)} messages over {args.lab_s:g} lab-s ({per_lab_s:.0f}/lab-s)"
          f"{', with HLC timestamps' if args.hlc else ''}")
    with tempfile.TemporaryDirectory() as tmp:
        best: tuple[float, float] | None = None
        for i in range(args.repeat):
            record_s, close_s = run(Path(tmp), keys, stream, f"bench-{i}")
            if best is None or record_s + close_s < sum(best):
                best = record_s, close_s
    assert best is not None
    record_s, close_s = best
    total_us = (record_s + close_s) / len(stream) * 1e6
    print(f"write {record_s / len(stream) * 1e6:.2f} us/message, close "
          f"{close_s / len(stream) * 1e6:.2f} us/message, total {total_us:.2f} us/message "
          f"({total_us * per_lab_s / 1e3:.1f} ms per lab-s at this mix; best of "
          f"{args.repeat})")


if __name__ == "__main__":
    main()
