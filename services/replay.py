"""`fixlab replay`: republish a recorded session over Zenoh with its recorded timing.

Messages go out in the order and at the pace the recorder received them (scaled by
`speed`; 0: as fast as possible), with the payload and attachment bytes that were
recorded, under the replay prefix (`fixlab-replay` unless told otherwise) so that a replay
cannot be mistaken for the live lab.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from protocol.keys import Keys
from services.recorder.store import SessionError, read_session


@dataclass(frozen=True, slots=True)
class ReplayStats:
    messages: int
    recorded_span_s: float
    wall_s: float
    prefix: str


def replay(session: zenoh.Session, path: Path, *, speed: float, prefix: str,
           topics: Sequence[str] = (), progress: bool = False) -> ReplayStats:
    if speed < 0:
        raise SessionError("--speed must be >= 0 (0: as fast as possible)")
    recorded = read_session(path)
    if not recorded.messages:
        raise SessionError(f"{path} holds no messages")
    source = Keys(recorded.messages[0].key.split("/", 1)[0])
    wanted = [t.strip("/") for t in topics]
    chosen = [m for m in recorded.messages
              if not wanted or any(source.with_prefix(m.key, "").lstrip("/") == t
                                   or m.key == t for t in wanted)]
    if not chosen:
        raise SessionError(f"none of the topics {', '.join(topics)} is in {path}")
    publishers: dict[str, zenoh.Publisher] = {}
    t0_ns = chosen[0].log_time_ns
    wall0 = time.monotonic()
    last_report = wall0
    try:
        for i, message in enumerate(chosen):
            if speed > 0:
                due = wall0 + (message.log_time_ns - t0_ns) / 1e9 / speed
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            key = source.with_prefix(message.key, prefix)
            if key not in publishers:
                publishers[key] = session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE)
            attachment = message.attachment
            if attachment is None:
                publishers[key].put(message.payload)
            else:
                publishers[key].put(message.payload, attachment=attachment)
            if progress and time.monotonic() - last_report > 1.0:
                print(f"\rreplayed {i + 1} of {len(chosen)} messages", end="", file=sys.stderr,
                      flush=True)
                last_report = time.monotonic()
    finally:
        for publisher in publishers.values():
            publisher.undeclare()
        if progress:
            print(file=sys.stderr)
    return ReplayStats(messages=len(chosen),
                       recorded_span_s=(chosen[-1].log_time_ns - t0_ns) / 1e9,
                       wall_s=time.monotonic() - wall0, prefix=prefix)
