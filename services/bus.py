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
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Generic, Protocol, TypeVar

import msgspec

from protocol.codec import encode

if TYPE_CHECKING:
    import zenoh

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)

# How long `ask` waits for a reply unless told.
ASK_TIMEOUT_S = 2.0
# The error payload Zenoh itself replies with when no reply came within the timeout (a
# service's own refusals are ErrorReply JSON).
ZENOH_TIMEOUT = b"Timeout"
# A subscriber's own FIFO between Zenoh's receiving thread and the thread of ours that drains
# it (Drain): 58 s of the head's 565 Hz record. Held in Rust, it fills without the GIL, and
# memory is taken only by what waits in it.
DRAIN_CAPACITY = 32_768
# Camera fields are 300 kB: 17 s of them at 59.94 Hz (300 MB at most).
FIELDS_DRAIN_CAPACITY = 1024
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


class Channel(Protocol[T_co]):
    """A subscriber's channel (a zenoh FifoChannel's handler): `recv` waits for the next
    item; both raise once the subscriber is undeclared and the channel is empty."""

    def recv(self) -> T_co: ...

    def try_recv(self) -> T_co | None: ...


class Subscription(Protocol[T_co]):
    """A subscriber on a channel (zenoh.Subscriber[Handler[Sample]])."""

    @property
    def handler(self) -> Channel[T_co]: ...

    def undeclare(self) -> None: ...


class Drain(Generic[T]):
    """What a subscriber receives, handed to `consume` on a thread of ours, in order.

    Zenoh's own callback subscriber runs a Python callback behind a FIFO of 256 samples:
    when the callback is held up (the interpreter busy elsewhere, a slow write), the FIFO
    fills, the session's receiving thread waits on it, and the router, unable to push to
    this link, stalls what it routes to everyone for up to 5 s and then closes the link
    (tests/e2e/test_held_up_subscribers.py). Here the subscriber's channel is its own FIFO
    of `capacity` (Rust, filled without the GIL), and a thread of ours takes from it.

    Nothing is dropped (a FIFO holds up instead): `capacity` samples taken in a row
    without the channel going empty mean it may have filled, and the receiving thread
    waited: counted in `full`, and told to `on_full` (with `capacity`) as it happens.
    `undeclare` stops the subscriber and returns once what it received is consumed."""

    def __init__(self, name: str, subscription: Subscription[T], consume: Callable[[T], None],
                 *, capacity: int, on_full: Callable[[int], None]) -> None:
        self.name, self.capacity = name, capacity
        self.full = 0
        self._subscription = subscription
        self._channel = subscription.handler  # (kept: an undeclared subscriber hides it)
        self._consume, self._on_full = consume, on_full
        self._thread = threading.Thread(target=self._run, name=f"drain {name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        item: T | None
        while True:
            try:
                item = self._channel.recv()
            except Exception:  # (zenoh.ZError) undeclared, and nothing left in it
                return
            taken = 0
            while item is not None:
                taken += 1
                if taken == self.capacity:
                    self.full += 1
                    self._on_full(taken)
                try:
                    self._consume(item)
                except Exception:  # one bad sample never ends the drain
                    logging.getLogger(__name__).exception("%s: a sample failed", self.name)
                try:
                    item = self._channel.try_recv()
                except Exception:
                    return

    def undeclare(self) -> None:
        self._subscription.undeclare()
        if threading.current_thread() is not self._thread:
            self._thread.join()


def drained(session: zenoh.Session, key: str, consume: Callable[[zenoh.Sample], None], *,
            capacity: int, on_full: Callable[[int], None]) -> Drain[zenoh.Sample]:
    """A subscriber on `key` with its own FIFO of `capacity`, drained to `consume` (Drain,
    which takes `capacity` samples in a row as the FIFO having filled)."""
    import zenoh  # (here: the virtual engine imports this module without Zenoh)

    return Drain(key, session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity)),
                 consume, capacity=capacity, on_full=on_full)


def utc_clock(epoch_s: float | None = None) -> str:
    """A time of day as said to a user, UTC to the millisecond (now, unless given)."""
    epoch_s = time.time() if epoch_s is None else epoch_s
    return time.strftime("%H:%M:%S", time.gmtime(epoch_s)) + f".{int(epoch_s % 1 * 1000):03d}Z"


def watch_router_links(session: zenoh.Session, on_lost: Callable[[str], None]) -> Declared:
    """Call `on_lost` with the time (utc_clock) whenever this session's link to a router
    closes: the router went away, or closed the link because it could not push to it (this
    process held up). Its samples meanwhile are lost, and every token it knew of seems to
    vanish at once: only this tells that from the lab itself going away."""
    import zenoh  # (here: the virtual engine imports this module without Zenoh)

    def event(change: zenoh.TransportEvent) -> None:
        if (change.kind == zenoh.SampleKind.DELETE
                and change.transport.whatami == zenoh.WhatAmI.ROUTER):
            on_lost(utc_clock())

    return session.info.declare_transport_events_listener(event)
