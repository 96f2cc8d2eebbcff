"""`fixlab replay`: republish a recorded session over Zenoh with its recorded timing.

Messages go out in the order and at the pace the recorder received them (scaled by
`speed`; 0: as fast as possible), with the payload and attachment bytes that were
recorded, under the replay prefix (`fixlab-replay` unless told otherwise) so that a replay
cannot be mistaken for the live lab. Into the live lab's prefix only with `live` (`--live`), and
then never the keys its services act on (commands, and the head's and vision's inputs) unless
`allow_commands` as well: a replay must not drive the arm or the pan by accident.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import zenoh

from protocol.keys import DEFAULT_PREFIX, Keys
from services.recorder.store import Recorded, SessionError, read_session

# Keys a live service acts on: the world moves the pan, the zoom and the arm on world/cmd/*;
# the head commands the pan from vision/error and world/encoder; vision matches world/@field.
ACTED_ON: Final = ("world_cmd_pan", "world_cmd_zoom", "world_cmd_arc", "vision_error",
                   "world_encoder", "world_field")


class ReplayRefused(ValueError):
    """A replay that would publish into the live lab without being told to."""


def check_target(source: Keys, keys: Sequence[str], prefix: str, *, live_prefix: str,
                 live: bool, allow_commands: bool) -> None:
    """Refuse a replay of `keys` (recorded under `source`) under `prefix` that reaches the
    live lab at `live_prefix` without `live`, or its services' inputs without
    `allow_commands`."""
    if prefix != live_prefix:
        return
    if not live:
        raise ReplayRefused(f"the prefix {prefix!r} is the live lab's: its services would act "
                            "on the replay; give --live to publish there on purpose")
    acted_on = {source.with_prefix(str(getattr(source, n)), "").lstrip("/") for n in ACTED_ON}
    driving = sorted({k for k in (source.with_prefix(key, "").lstrip("/") for key in keys)
                      if k in acted_on or k.startswith("world/cmd/")})
    if driving and not allow_commands:
        raise ReplayRefused(f"--live would replay {', '.join(driving)}, which the live lab's "
                            "services act on (it would move the arm or the pan); choose other "
                            "--topics, or add --allow-commands")


@dataclass(frozen=True, slots=True)
class ReplayStats:
    messages: int
    recorded_span_s: float
    wall_s: float
    prefix: str


@dataclass(frozen=True, slots=True)
class ReplayPlan:
    """What a replay will publish: the chosen messages of a session, and under which prefix."""

    path: Path
    source: Keys
    messages: list[Recorded]
    prefix: str


def plan_replay(path: Path, *, prefix: str, topics: Sequence[str] = (),
                live_prefix: str = DEFAULT_PREFIX, live: bool = False,
                allow_commands: bool = False) -> ReplayPlan:
    """Choose what to replay (SessionError) and refuse what must not reach the live lab
    (ReplayRefused, see check_target), before anything is sent."""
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
    check_target(source, sorted({m.key for m in chosen}), prefix, live_prefix=live_prefix,
                 live=live, allow_commands=allow_commands)
    return ReplayPlan(path=path, source=source, messages=chosen, prefix=prefix)


def replay(session: zenoh.Session, plan: ReplayPlan, *, speed: float,
           progress: bool = False) -> ReplayStats:
    """Republish a plan's messages at their recorded pace (scaled by `speed`)."""
    if speed < 0:
        raise SessionError("--speed must be >= 0 (0: as fast as possible)")
    chosen, source, prefix = plan.messages, plan.source, plan.prefix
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
