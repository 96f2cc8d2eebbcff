"""The one transport seam under every service (the role httpx's transport plays).

A service's cycle (in its core) talks to a `Bus`: it publishes messages on keys, takes what
arrived on a key (all since the last take, or the newest), answers a key with a handler
that gets the query's parameters and returns the reply (or raises QueryError), and declares
its liveliness. Two implementations: Zenoh (services.runner.ServiceContext, the live lab)
and the discrete-event time line (services.virtual.VirtualBus). Nothing behind this seam
sees a zenoh.Query or zenoh.Sample.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

import msgspec

from protocol.codec import encode

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)

# How long `ask` waits for a reply unless told.
ASK_TIMEOUT_S = 2.0
# The error payload Zenoh itself replies with when no reply came within the timeout (a
# service's own refusals are ErrorReply JSON).
ZENOH_TIMEOUT = b"Timeout"
# A reply: a message (encoded as JSON on the wire) or JSON text already made.
Reply = msgspec.Struct | str | bytes
Answer = Callable[[Mapping[str, str]], Reply]


def reply_payload(reply: Reply) -> bytes:
    """What a handler's reply carries on the wire (a message as JSON, text as UTF-8)."""
    if isinstance(reply, msgspec.Struct):
        return encode(reply)
    return reply.encode() if isinstance(reply, str) else reply


@dataclass(frozen=True, slots=True)
class Received(Generic[T_co]):
    """One message as it arrived: decoded (raw bytes for `bytes`), its attachment, and when
    it arrived on the receiving service's clock."""

    message: T_co
    received_s: float
    attachment: bytes | None = None


class Inbox(Protocol[T]):
    """What arrived on one key, in order, until taken."""

    def all(self) -> list[Received[T]]:
        """Everything that arrived since the last take (oldest first)."""

    def newest(self) -> Received[T] | None:
        """The newest of what arrived since the last take (the rest is dropped)."""


@dataclass(frozen=True, slots=True)
class Sample:
    """One message as a tap hears it, raw: its key, payload and attachment, the transport's
    timestamp (Zenoh's HLC; None in virtual time), and its arrival on the receiver's clock."""

    key: str
    payload: bytes
    attachment: bytes | None
    hlc: str | None
    received_s: float


class Declared(Protocol):
    def undeclare(self) -> None:
        """Stop: nothing more arrives through it."""


class Bus(Protocol):
    def publish(self, key: str, message: msgspec.Struct | bytes,
                attachment: bytes | None = None) -> None:
        """Send a message (raw bytes are sent as they are) to every subscriber of `key`."""

    def take(self, key: str, message_type: type[T], *,
             on_arrival: Callable[[], None] | None = None) -> Inbox[T]:
        """Subscribe to `key`: what arrives queues in the returned inbox (malformed
        messages are counted and said, never queued). `on_arrival` is called at each
        arrival (to wake a thread, or schedule the step that takes it)."""

    def answer(self, key: str, handler: Answer) -> None:
        """Answer queries on `key`: the handler's reply, or QueryError's ErrorReply."""

    def declare_liveliness(self, key: str) -> None:
        """Say this service is alive under `key` until it stops."""

    # --- what a recorder needs beyond a service's own keys ---------------------------------

    def tap(self, key_expr: str, on_sample: Callable[[Sample], None]) -> Declared:
        """Every message on the keys `key_expr` matches (`*` one chunk, `**` any; a
        verbatim `@` chunk only by name), raw, handed over as it arrives, until undeclared."""

    def watch_liveliness(self, key_expr: str, on_change: Callable[[str, bool], None]
                         ) -> Declared:
        """Tokens matching `key_expr` as they are declared (True) and go (False)."""

    def is_alive(self, key: str) -> bool:
        """Whether a liveliness token `key` exists now."""

    def ask_all(self, key_expr: str) -> list[Sample]:
        """The replies of every service answering `key_expr` (refusals left out)."""

    # --- what a service that commands another needs -----------------------------------------

    def ask(self, key: str, params: Mapping[str, str], *, timeout_s: float = ASK_TIMEOUT_S
            ) -> bytes:
        """The reply of the service answering `key` to `params`; QueryError with what it
        said when it refuses, or when nobody answers within `timeout_s`."""


def key_matches(key_expr: str, key: str) -> bool:
    """Whether `key` is one of the keys `key_expr` names, as Zenoh matches them: `*` is one
    chunk, `**` any number, and a chunk starting with `@` only by itself."""
    return _chunks_match(key_expr.split("/"), key.split("/"))


def _chunks_match(expr: list[str], key: list[str]) -> bool:
    if not expr:
        return not key
    head, rest = expr[0], expr[1:]
    if head == "**":
        return any(_chunks_match(rest, key[i:]) for i in range(len(key) + 1)
                   if not any(c.startswith("@") for c in key[:i]))
    if not key:
        return False
    if head == "*":
        return not key[0].startswith("@") and _chunks_match(rest, key[1:])
    return head == key[0] and _chunks_match(rest, key[1:])


def newest_of(received: list[Received[T]]) -> Received[T] | None:
    """The last of a take (the inboxes' `newest`)."""
    return received[-1] if received else None


def messages(received: list[Received[T]]) -> list[T]:
    """The messages of a take, without their arrival times."""
    return [r.message for r in received]


class Sequences:
    """The next sequence number of each key a service publishes on, from 0."""

    def __init__(self) -> None:
        self._next: dict[str, itertools.count[int]] = {}

    def next(self, key: str) -> int:
        counter = self._next.get(key)
        if counter is None:
            counter = self._next[key] = itertools.count()
        return next(counter)
