"""The recorder's pure core: which messages a session keeps, and what it counts.

Every message is kept byte for byte, except camera fields, which are large (about 550 MB
per minute raw): a session keeps none, all (frames=1) or every n-th (frames=n, by the
field's sequence number). Per channel it counts the messages and the gaps in the senders'
sequence numbers: a gap is a message that was published but never arrived. A jump by more
than MAX_PLAUSIBLE_JUMP (forward or back), or back to a number already seen that fills no
gap, is not a run of lost messages but a reset (a sender that restarted, a second sender,
or a forged sequence number): it is counted apart, and the channel's count goes on from
the new number, so one bad number cannot claim a billion gaps.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import msgspec

from protocol.keys import Keys
from protocol.messages import SessionInfo
from services.outcome import describe, stream_problems

MAX_TRACKED_GAP = 10_000  # longer gaps are counted, but not waited for
# The largest jump counted as lost messages: 10,000 is 17 s of the fastest stream (565 Hz),
# far longer than any queue between a sender and the recorder holds.
MAX_PLAUSIBLE_JUMP = 10_000


class _Stamped(msgspec.Struct, gc=False):  # (two numbers, no cycles: not the GC's to track)
    """The two fields every fixlab message has, read without decoding the rest."""

    stamp_s: float | None = None
    seq: int | None = None


_STAMPED = msgspec.json.Decoder(_Stamped)


def sender_stamp(payload: bytes) -> tuple[float | None, int | None]:
    """The sender's stamp and sequence number of a JSON message, if it has them."""
    try:
        stamped = _STAMPED.decode(payload)
    except (msgspec.DecodeError, UnicodeDecodeError):
        return None, None
    return stamped.stamp_s, stamped.seq


@dataclass
class SessionBook:
    """Counts and sequence gaps, per channel, for one session."""

    keys: Keys
    frames: int = 0  # 0 none, 1 all, n every n-th
    counts: Counter[str] = field(default_factory=Counter)
    gaps: Counter[str] = field(default_factory=Counter)
    resets: Counter[str] = field(default_factory=Counter)  # implausible jumps, per channel
    frames_skipped: int = 0
    _last_seq: dict[str, int] = field(default_factory=dict)
    _missing: dict[str, set[int]] = field(default_factory=dict)
    _field_key: str = field(init=False, repr=False, compare=False)  # asked of every message

    def __post_init__(self) -> None:
        self._field_key = self.keys.world_field

    def is_field(self, key: str) -> bool:
        return key == self._field_key

    def admit(self, key: str, seq: int | None) -> bool:
        """Whether to record this message; counts it, and the gaps in the sender's sequence
        (a message that arrives late, out of order, fills its gap again)."""
        if seq is not None:
            self.count_sequence(key, seq)
        if self.is_field(key) and not (self.frames and seq is not None and
                                       seq % self.frames == 0):
            self.frames_skipped += 1
            return False
        self.counts[key] += 1
        return True

    def count_sequence(self, key: str, seq: int) -> None:
        """Count the gaps (or a reset) that this sequence number shows on its channel."""
        last = self._last_seq.get(key)
        if last is not None and seq == last + 1:  # nearly every message: no gap to count
            self._last_seq[key] = seq  # (nor one to fill: the missing are all below `last`)
            return
        missing = self._missing.setdefault(key, set())
        # A jump too far to be lost messages, or a number already seen that fills no gap
        # (a sender that restarted, or a second one interleaving): not lost messages, but
        # a stream that starts again; counted on from here.
        if last is not None and (abs(seq - last) > MAX_PLAUSIBLE_JUMP
                                 or (seq <= last and seq not in missing)):
            self.resets[key] += 1
            missing.clear()
            self._last_seq[key] = seq
            return
        if last is not None and seq > last + 1:
            missing.update(range(last + 1, min(seq, last + 1 + MAX_TRACKED_GAP)))
            self.gaps[key] += seq - last - 1
        elif seq in missing:
            missing.discard(seq)
            self.gaps[key] -= 1
        if last is None or seq > last:
            self._last_seq[key] = seq

    def tallies(self) -> dict[str, dict[str, int]]:
        """What a SessionInfo reports of this book: message counts, gaps and resets (the
        channels that had any)."""
        return {"message_counts": dict(self.counts),
                "gaps": {k: v for k, v in self.gaps.items() if v},
                "seq_resets": {k: v for k, v in self.resets.items() if v}}


def session_name(requested: str, started_utc: str) -> str:
    """A file-safe session name: the start time, then what the caller asked for."""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", requested).strip("-.")[:80] or "session"
    return f"{started_utc}-{slug}"


CLIENT_ID = re.compile(r"[A-Za-z0-9._-]{1,80}")


def client_problem(client: str, keys: Keys, token_seen: Callable[[str], bool]) -> str | None:
    """What is wrong with a query's `client` (the id of the recorder/client token its
    caller holds: the recorder's sessions and the zoom controller end when it goes), if
    anything."""
    if not CLIENT_ID.fullmatch(client):
        return "client must be 1-80 of A-Z a-z 0-9 . _ -"
    if not token_seen(keys.recorder_client(client)):
        return (f"client={client}: declare the liveliness token {keys.recorder_client(client)}"
                " first")
    return None


# How long a client's token stays gone before its session is failed for it: when this
# recorder's own link to the router closes, every token it knew of vanishes at once, and the
# link's own event (on another thread) may come a moment later.
CLIENT_GONE_GRACE_S = 2.0


def why_close(*, now_s: float, last_data_s: float, idle_close_s: float, failure: str | None,
              link_lost_at: str | None = None, dropped: int = 0,
              client_gone_s: float | None = None) -> str | None:
    """Why an open session must end now without being told (None: it goes on): its file
    failed, the recorder's own link to the router closed at `link_lost_at` (what the lab
    sent meanwhile never came), the recorder dropped samples it could not keep up with,
    the client that started it is gone (its token gone since `client_gone_s`, for
    CLIENT_GONE_GRACE_S), or nothing arrived under the prefix for idle_close_s (the
    router or the whole lab went away)."""
    if failure is not None:
        return failure
    if link_lost_at is not None:
        return (f"the recorder lost its link to the router at {link_lost_at} (the router "
                "went away, or closed the link because the recorder did not take what it "
                "sent): what the lab sent meanwhile is missing")
    if dropped:
        return (f"the recorder fell behind and dropped {dropped} samples (its writer's "
                "queue was full: the disk or the machine too slow)")
    if client_gone_s is not None and now_s - client_gone_s >= CLIENT_GONE_GRACE_S:
        return "the client that started it went away (its recorder/client token is gone)"
    if now_s - last_data_s > idle_close_s:
        return f"no data for {idle_close_s:g} s (the router or the lab went away)"
    return None


def session_end(info: SessionInfo, book: SessionBook, *, outcome: str, reason: str,
                duration_s: float, failure: str | None = None) -> SessionInfo:
    """What a session says of itself as it closes: how it ended (a write failure first: the
    first reason is the true one), how long it lasted, and its book's tallies."""
    if failure is not None:
        outcome, reason = "failed", failure
    ended = msgspec.structs.replace(info, state=outcome, reason=reason, duration_s=duration_s,
                                    **book.tallies())
    # A run told completed whose data streams are not whole did not record what it claims:
    # the session says so itself (as the run's verdict does: outcome.session_problems).
    streams = stream_problems(ended, book.keys) if outcome == "completed" else []
    if streams:
        ended = msgspec.structs.replace(ended, state="failed", reason=describe(streams))
    return ended
