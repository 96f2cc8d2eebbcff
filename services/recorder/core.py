"""The recorder's pure core: which messages a session keeps, and what it counts.

Every message is kept byte for byte, except camera fields, which are large (about 550 MB
per minute raw): a session keeps none, all (frames=1) or every n-th (frames=n, by the
field's sequence number). Per channel it counts the messages and the gaps in the senders'
sequence numbers: a gap is a message that was published but never arrived.
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field

import msgspec

from protocol.keys import Keys

MAX_TRACKED_GAP = 10_000  # longer gaps are counted, but not waited for


class _Stamped(msgspec.Struct):
    """The two fields every fixlab message has, read without decoding the rest."""

    stamp_s: float | None = None
    seq: int | None = None


def sender_stamp(payload: bytes) -> tuple[float | None, int | None]:
    """The sender's stamp and sequence number of a JSON message, if it has them."""
    try:
        stamped = msgspec.json.decode(payload, type=_Stamped)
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
    frames_skipped: int = 0
    _last_seq: dict[str, int] = field(default_factory=dict)
    _missing: dict[str, set[int]] = field(default_factory=dict)

    def is_field(self, key: str) -> bool:
        return key == self.keys.world_field

    def admit(self, key: str, seq: int | None) -> bool:
        """Whether to record this message; counts it, and the gaps in the sender's sequence
        (a message that arrives late, out of order, fills its gap again)."""
        if seq is not None:
            last = self._last_seq.get(key)
            missing = self._missing.setdefault(key, set())
            if last is not None and seq > last + 1:
                missing.update(range(last + 1, min(seq, last + 1 + MAX_TRACKED_GAP)))
                self.gaps[key] += seq - last - 1
            elif seq in missing:
                missing.discard(seq)
                self.gaps[key] -= 1
            if last is None or seq > last:
                self._last_seq[key] = seq
        if self.is_field(key) and not (self.frames and seq is not None and
                                       seq % self.frames == 0):
            self.frames_skipped += 1
            return False
        self.counts[key] += 1
        return True


def session_name(requested: str, started_utc: str) -> str:
    """A file-safe session name: the start time, then what the caller asked for."""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", requested).strip("-.")[:80] or "session"
    return f"{started_utc}-{slug}"
