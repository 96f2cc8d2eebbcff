"""The virtual engine's transport: a discrete-event time line (Scheduler) and Zenoh's
routing as the lab uses it on that time line (VirtualNetwork), with one Bus
(services.bus) per service (VirtualBus). Exact keys, bytes on the wire, each delivery a
transport time after its publication; queries answered at once."""

from __future__ import annotations

import functools
import heapq
import itertools
from collections import defaultdict, deque
from collections.abc import Callable, Mapping
from typing import Generic, TypeVar, cast

import msgspec

from protocol.clock import ServiceClock
from protocol.codec import decode, encode
from services.bus import (
    ASK_TIMEOUT_S,
    Answer,
    Declared,
    Inbox,
    Received,
    Reply,
    Sample,
    key_matches,
    newest_of,
    reply_payload,
)
from services.params import QueryError

Deliver = Callable[[bytes, bytes | None], None]
T = TypeVar("T")


class Scheduler:
    """A discrete-event time line: actions run in time order (ties in the order given)."""

    def __init__(self) -> None:
        self.now_s = 0.0
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._order = itertools.count()
        self.events = 0

    def at(self, time_s: float, action: Callable[[], None]) -> None:
        heapq.heappush(self._queue, (time_s, next(self._order), action))

    def every(self, period_s: float, first_s: float, action: Callable[[], None]) -> None:
        """Run `action` at first_s and every period_s after, counted from first_s (no drift
        from summing)."""
        counter = itertools.count()

        def tick() -> None:
            action()
            self.at(first_s + next(counter) * period_s, tick)

        next(counter)
        self.at(first_s, tick)

    def run_until(self, done: Callable[[], bool], limit_s: float) -> bool:
        """Run events until `done()` (checked after each) or time reaches limit_s; whether
        `done()` came true."""
        queue, pop, events = self._queue, heapq.heappop, 0
        try:
            while queue:
                if done():
                    return True
                if queue[0][0] > limit_s:
                    self.now_s = limit_s
                    return False
                self.now_s, _, action = pop(queue)
                action()
                events += 1
            return done()
        finally:
            self.events += events


class VirtualNetwork:
    """Zenoh's routing as the lab uses it, on the scheduler: exact keys, bytes on the wire,
    each delivery `transport_s` after the publication (later for the keys in `later_s`,
    whose subscribers take them up later); queries answered at once."""

    def __init__(self, scheduler: Scheduler, transport_s: float,
                 later_s: Mapping[str, float] | None = None) -> None:
        self.scheduler = scheduler
        self.transport_s = transport_s
        self.later_s = dict(later_s or {})
        self._subscribers: dict[str, list[Deliver]] = defaultdict(list)
        self.answers: dict[str, Answer] = {}
        self.alive: set[str] = set()
        self.taps: list[Callable[[str, bytes, bytes | None, float], None]] = []
        self.watchers: list[tuple[str, Callable[[str, bool], None]]] = []

    def held(self, entries: list[T], entry: T) -> Declared:
        """`entry` in `entries` until undeclared."""
        entries.append(entry)

        class Held:
            def undeclare(self) -> None:
                if entry in entries:
                    entries.remove(entry)

        return Held()

    def endpoint(self, clock: ServiceClock) -> VirtualBus:
        """One service's Bus, stamping arrivals on its clock."""
        return VirtualBus(self, clock)

    def subscribe(self, key: str, deliver: Deliver) -> None:
        self._subscribers[key].append(deliver)

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        scheduler = self.scheduler
        arrives_s = scheduler.now_s + self.transport_s
        taken_s = arrives_s + self.later_s.get(key, 0.0)
        decoded: dict[type, object] = {}  # a message to several inboxes is decoded once
        for deliver in self._subscribers.get(key, ()):
            inbox = getattr(deliver, "__self__", None)
            if not isinstance(inbox, _VirtualInbox):
                scheduler.at(taken_s, functools.partial(deliver, payload, attachment))
            elif inbox.polled:  # taken when its service polls: no event needed to arrive
                inbox.due.append((taken_s, inbox.decoded(payload, decoded), attachment))
            else:
                scheduler.at(taken_s, functools.partial(
                    inbox.receive, inbox.decoded(payload, decoded), attachment))
        for tap in self.taps:  # the recorder: written as it arrives, no event needed
            tap(key, payload, attachment, arrives_s)

    def token_gone(self, key: str) -> None:
        """A liveliness token goes (its holder died), as Zenoh tells the watchers."""
        self.alive.discard(key)
        for key_expr, on_change in self.watchers:
            if key_matches(key_expr, key):
                on_change(key, False)

    def query(self, key: str, params: Mapping[str, str]) -> Reply:
        """Ask the service answering `key` (QueryError as it raises it)."""
        return self.answers[key](params)


class _VirtualInbox(Generic[T]):
    """What arrived on one key for one service. An inbox without `on_arrival` is only
    polled: its messages wait in `due` with their arrival times, and a poll takes those
    that have arrived by then (the same as an event at each arrival, for far less)."""

    def __init__(self, message_type: type[T], clock: ServiceClock,
                 on_arrival: Callable[[], None] | None, scheduler: Scheduler) -> None:
        self._type, self._clock, self._on_arrival = message_type, clock, on_arrival
        self._queue: list[Received[T]] = []
        self.polled = on_arrival is None
        self.due: deque[tuple[float, T, bytes | None]] = deque()  # (arrives_s, ...) in order
        self._scheduler = scheduler

    def deliver(self, payload: bytes, attachment: bytes | None) -> None:
        self.receive(self.decoded(payload, {}), attachment)

    def decoded(self, payload: bytes, done: dict[type, object]) -> T:
        """The payload as this inbox takes it (decoded, or kept in `done` by type)."""
        if self._type is bytes:
            return cast(T, payload)
        message = done.get(self._type)
        if message is None:
            message = done[self._type] = decode(payload, self._type)
        return cast(T, message)

    def receive(self, message: T, attachment: bytes | None) -> None:
        self._queue.append(Received(message, self._clock.now_s(), attachment))
        if self._on_arrival is not None:
            self._on_arrival()

    def all(self) -> list[Received[T]]:
        due, now_s, reading_at = self.due, self._scheduler.now_s, self._clock.reading_at
        while due and due[0][0] <= now_s:
            arrives_s, message, attachment = due.popleft()
            self._queue.append(Received(message, reading_at(arrives_s), attachment))
        taken, self._queue = self._queue, []
        return taken

    def newest(self) -> Received[T] | None:
        return newest_of(self.all())


class VirtualBus:
    """One service's Bus on the virtual network."""

    def __init__(self, network: VirtualNetwork, clock: ServiceClock) -> None:
        self.network, self.clock = network, clock

    def publish(self, key: str, message: msgspec.Struct | bytes,
                attachment: bytes | None = None) -> None:
        self.network.put(key, message if isinstance(message, bytes) else encode(message),
                         attachment)

    def take(self, key: str, message_type: type[T], *,
             on_arrival: Callable[[], None] | None = None) -> Inbox[T]:
        inbox = _VirtualInbox(message_type, self.clock, on_arrival, self.network.scheduler)
        self.network.subscribe(key, inbox.deliver)
        return inbox

    def answer(self, key: str, handler: Answer) -> None:
        self.network.answers[key] = handler

    def declare_liveliness(self, key: str) -> None:
        self.network.alive.add(key)
        for key_expr, on_change in self.network.watchers:
            if key_matches(key_expr, key):
                on_change(key, True)

    def tap(self, key_expr: str, on_sample: Callable[[Sample], None]) -> Declared:
        """Called at each publication it matches, with the sample's arrival (no event on
        the time line: a tap only records)."""
        clock, matches = self.clock, functools.lru_cache(maxsize=256)(
            functools.partial(key_matches, key_expr))

        def heard(key: str, payload: bytes, attachment: bytes | None, arrives_s: float) -> None:
            if matches(key):
                on_sample(Sample(key, payload, attachment, None, clock.reading_at(arrives_s)))

        return self.network.held(self.network.taps, heard)

    def watch_liveliness(self, key_expr: str, on_change: Callable[[str, bool], None]
                         ) -> Declared:
        for key in sorted(self.network.alive):  # the tokens already there, as Zenoh says them
            if key_matches(key_expr, key):
                on_change(key, True)
        return self.network.held(self.network.watchers, (key_expr, on_change))

    def is_alive(self, key: str) -> bool:
        return key in self.network.alive

    def ask(self, key: str, params: Mapping[str, str], *, timeout_s: float = ASK_TIMEOUT_S
            ) -> bytes:
        # (answered at once on the time line: `timeout_s` never runs out)
        handler = self.network.answers.get(key)
        if handler is None:
            raise QueryError(f"nobody answered {key}")
        return reply_payload(handler(params))

    def ask_all(self, key_expr: str) -> list[Sample]:
        replies = []
        for key, handler in self.network.answers.items():
            if key_matches(key_expr, key):
                try:
                    out = handler({})
                except QueryError:
                    continue
                replies.append(Sample(key, reply_payload(out), None, None, self.clock.now_s()))
        return replies
