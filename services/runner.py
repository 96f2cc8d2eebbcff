"""The runner every service shares, shaped like the zenoh-python examples.

Each service module has `main(config)` (the runner) and parses arguments only under
`__main__`/`fixlab service NAME`. The runner opens the one Zenoh session, declares the
service's liveliness token `<prefix>/alive/<service>`, wraps callbacks so bad input is
counted and logged but never fatal, and on SIGTERM/SIGINT undeclares everything, closes the
session and returns 0.
"""

from __future__ import annotations

import argparse
import json
import logging
import logging.handlers
import os
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, Literal, TypeVar, cast

import msgspec
import zenoh

from protocol.clock import ServiceClock, Stamper
from protocol.codec import DecodeError, decode, encode
from protocol.config import ConfigError, ServiceConfig, load_config
from protocol.keys import Keys
from protocol.messages import ErrorReply
from services import realtime, security
from services.bus import (
    ASK_TIMEOUT_S,
    DRAIN_CAPACITY,
    FIELDS_DRAIN_CAPACITY,
    ZENOH_TIMEOUT,
    Answer,
    Bus,
    Declared,
    Inbox,
    Received,
    Sample,
    drained,
    newest_of,
    reply_payload,
)
from services.params import QueryError, only
from services.reporting import Throttle, shorten

T = TypeVar("T")
Mode = Literal["client", "peer", "router"]

# How long a service keeps trying to reach the router at start-up (compose may start it first).
CONNECT_TIMEOUT_MS = 15_000
# How often a loop service puts Zenoh's new transport threads on SCHED_FIFO.
TRANSPORT_RECHECK_S = 1.0
# What a polled inbox holds until taken. Zenoh's channel blocks the session's receiving thread
# when full, and with it everything else that session hears: with the default 256 samples, a
# zoom controller whose decision took longer than 256 of the head's 565 Hz records (0.45 s)
# asked head/zoom with the reply queued behind records it could not take while it waited,
# timed out after 2 s, and did so at every cycle after (issue 17). This holds 14 s of a
# 565 Hz stream. (A ring that drops its oldest never blocks, but with one the live zoom
# controller's decisions came up to 0.5-0.7 s apart at a load of 8-12 and an amplitude step
# lost the target in 4 runs of 4; with the FIFO, 0.12 s and none of 2 at a load of 11-13.)
POLLED_CAPACITY = 8192


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every service takes."""
    parser.add_argument("--connect", "-e", action="append", metavar="ENDPOINT", help=(
                        "Zenoh endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)"))
    parser.add_argument("--listen", "-l", action="append", metavar="ENDPOINT", help=(
                        "Zenoh endpoint to listen on (repeatable); a service that listens "
                        "runs as a Zenoh peer and links directly to the other peers it hears "
                        "of through the router (tcp/127.0.0.1:0: any free port)"))
    parser.add_argument("--config", "-c", type=Path, metavar="FILE",
                        help="TOML configuration file (see protocol/config.py)")
    parser.add_argument("--tls-dir", metavar="DIR", help=(
                        "folder of `fixlab certs`: mutual TLS with DIR/ca.crt and this "
                        "service's DIR/NAME.crt and NAME.key; a router also enforces the "
                        "lab's access rules"))
    parser.add_argument("--prefix", help="key prefix of the lab (default fixlab)")
    parser.add_argument("--clock-offset-s", type=float, metavar="S",
                        help="offset of this service's clock, in seconds")
    parser.add_argument("--clock-drift-ppm", type=float, metavar="PPM",
                        help="drift of this service's clock, in parts per million")
    parser.add_argument("--log-level", default="INFO",
                        choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    """The configuration file (if any) with the command-line flags laid over it."""
    config = load_config(args.config)
    overrides: dict[str, Any] = {}
    if args.connect:
        overrides["connect"] = tuple(args.connect)
    if args.listen:
        overrides["listen"] = tuple(args.listen)
    for name in ("prefix", "tls_dir", "clock_offset_s", "clock_drift_ppm"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    try:
        return msgspec.structs.replace(config, **overrides)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


def zenoh_config(config: ServiceConfig, mode: Mode = "client", name: str = "") -> zenoh.Config:
    """A Zenoh configuration: the given endpoints, multicast scouting off, timestamps on;
    with `config.tls_dir`, mutual TLS as `name` (and, in a router, the lab's access rules)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if mode == "router":
        conf.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(config.router_connect)))
    else:
        conf.insert_json5("connect/endpoints", json.dumps(list(config.connect)))
        conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
        if config.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if config.tls_dir:
        used = ((*config.listen, *config.router_connect) if mode == "router"
                else (*config.connect, *config.listen))
        plain = [e for e in used if not e.startswith("tls/")]
        if plain:  # a secure service has no plain links (the router would deny them anyway)
            raise security.CertError(f"with a TLS folder every endpoint must be tls/: {plain}")
        identity = security.Identity.in_folder(Path(config.tls_dir), name)
        conf.insert_json5("transport/link/tls", json.dumps(
            security.tls_settings(identity, listen=mode == "router")))
        if mode == "router":
            conf.insert_json5("access_control", json.dumps(
                security.access_control(config.prefix)))
    # Every sample gets an HLC timestamp, which the recorder keeps.
    conf.insert_json5("timestamping/enabled", json.dumps({"router": True, "peer": True,
                                                          "client": True}))
    return conf


@dataclass
class ServiceContext:
    """What a service's setup function gets: its keys, clock, a logger, and the Bus over
    its Zenoh session (services.bus: publish, take, answer, declare_liveliness).

    Everything declared through it is undeclared when the service stops.
    """

    name: str
    session: zenoh.Session
    config: ServiceConfig
    keys: Keys
    clock: ServiceClock
    stamper: Stamper
    log: logging.Logger
    stop: threading.Event
    bad_input: Counter[str] = field(default_factory=Counter)
    # What the service chose at start-up beyond its configuration (the world's renderer, ...):
    # served with the configuration on <prefix>/config/<service>, and recorded per session.
    details: dict[str, Any] = field(default_factory=dict)
    _declared: list[Any] = field(default_factory=list)
    _at_stop: list[Callable[[], None]] = field(default_factory=list)
    _refusals: Throttle = field(default_factory=Throttle)
    _refusals_lock: threading.Lock = field(default_factory=threading.Lock)
    _publishers: dict[str, zenoh.Publisher] = field(default_factory=dict)

    def refusal(self, kind: str, detail: str) -> None:
        """Log a refused input: the first few a second of each kind, then a count."""
        with self._refusals_lock:
            now_s = time.monotonic()
            say = self._refusals.admit(kind, now_s)
            summaries = self._refusals.summaries(now_s)
        if say:
            self.log.warning("%s", detail)
        for what, held, span_s in summaries:
            self.log.warning("%d more refused on %s in the last %.1f s (not each logged)",
                             held, what, span_s)

    def keep_transport_realtime(self) -> None:
        """Keep Zenoh's rx and tx threads of this process on SCHED_FIFO under the loops'
        priority (services.realtime.transport_priority), rechecked once a second as links
        open, until the service stops; with realtime_priority 0, or where not permitted, a
        log line and the plain policy."""
        priority = realtime.transport_priority(self.config.realtime_priority)
        if priority <= 0:
            self.log.info("Zenoh transport threads: plain scheduling (realtime_priority = 0)")
            return

        def keep() -> None:
            while True:
                try:
                    moved = realtime.make_transport_threads_realtime(priority)
                except PermissionError:
                    self.log.warning("Zenoh transport threads: plain scheduling (SCHED_FIFO "
                                     "not permitted)")
                    return
                if moved:  # (rare: Zenoh starts them as links open)
                    self.log.info("Zenoh transport threads %s: SCHED_FIFO priority %d",
                                  ", ".join(sorted(moved)), priority)
                if self.stop.wait(TRANSPORT_RECHECK_S):
                    return

        threading.Thread(target=keep, name="transport-rt", daemon=True).start()

    def at_stop(self, stop_work: Callable[[], None]) -> None:
        """Run `stop_work` once the service is told to stop, before anything is undeclared
        (to join threads that still publish)."""
        self._at_stop.append(stop_work)

    # --- the Bus (services.bus): what cores and handlers use -----------------------------

    def publish(self, key: str, message: msgspec.Struct | bytes,
                attachment: bytes | None = None) -> None:
        """Publish reliably, blocking rather than dropping under load (one publisher a key,
        declared at the first publication)."""
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._publishers[key] = self.declare_publisher(key)
        payload = message if isinstance(message, bytes) else encode(message)
        publisher.put(payload, attachment=attachment)

    def take(self, key: str, message_type: type[T], *,
             on_arrival: Callable[[], None] | None = None) -> Inbox[T]:
        """An inbox on `key`. Without `on_arrival` it is polled: samples wait in Zenoh's
        FIFO of POLLED_CAPACITY until taken (a taker that falls that far behind holds up
        its session, said in the log), so no callback thread of Zenoh's takes the
        interpreter from a real-time loop (arrival is stamped when taken). With it, a
        callback stamps each arrival on this service's clock and calls `on_arrival`."""
        if on_arrival is None:
            subscriber = self.session.declare_subscriber(
                key, zenoh.handlers.FifoChannel(POLLED_CAPACITY))
            self._declared.append(subscriber)
            return _PolledInbox(self, key, message_type, subscriber)
        inbox: _PushedInbox[T] = _PushedInbox()

        def arrived(sample: zenoh.Sample) -> None:
            received = self._received(sample, key, message_type)
            if received is not None:
                inbox.add(received)
                on_arrival()

        self._declared.append(self.session.declare_subscriber(key, arrived))
        return inbox

    def answer(self, key: str, handler: Answer) -> None:
        """A queryable on `key` replying (on its own key) with what `handler` returns for
        the query's parameters; its errors are logged and answered, never fatal."""

        def reply(query: zenoh.Query) -> None:
            query.reply(key, reply_payload(handler(query_params(query))))

        self.declare_queryable(key, reply)

    def declare_liveliness(self, key: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key))

    def tap(self, key_expr: str, on_sample: Callable[[Sample], None]) -> Declared:
        """A subscriber on `key_expr` handing each sample over raw, with its HLC timestamp
        and its arrival on this service's clock (undeclared by the caller, or at stop), on
        a thread of ours (services.bus.Drain: a tap held up never holds up the session)."""

        def arrived(sample: zenoh.Sample) -> None:
            on_sample(Sample(
                str(sample.key_expr), sample.payload.to_bytes(),
                None if sample.attachment is None else sample.attachment.to_bytes(),
                None if sample.timestamp is None else str(sample.timestamp),
                self.clock.now_s()))

        def full(samples: int) -> None:
            self.log.warning("tap %s: %d samples waited in a row to be taken (its capacity): "
                             "this service's session heard nothing more until they were",
                             key_expr, samples)

        capacity = (FIELDS_DRAIN_CAPACITY if key_expr == self.keys.world_field
                    else DRAIN_CAPACITY)
        return self._held(drained(self.session, key_expr, arrived, capacity=capacity,
                                  on_full=full))

    def watch_liveliness(self, key_expr: str, on_change: Callable[[str, bool], None]
                         ) -> Declared:
        def changed(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        return self._held(self.session.liveliness().declare_subscriber(key_expr, changed))

    def _held(self, entity: Any) -> Declared:
        """`entity`, undeclared at stop unless its holder undeclares it first."""
        self._declared.append(entity)
        context = self

        class Held:
            def undeclare(self) -> None:
                if entity in context._declared:
                    context._declared.remove(entity)
                    entity.undeclare()

        return Held()

    def is_alive(self, key: str) -> bool:
        return any(reply.ok is not None
                   for reply in self.session.liveliness().get(key, timeout=2.0))

    def ask_all(self, key_expr: str) -> list[Sample]:
        """Every queryable's reply (QueryTarget.ALL), within 2 s."""
        return [Sample(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), None, None,
                       self.clock.now_s())
                for reply in self.session.get(key_expr, target=zenoh.QueryTarget.ALL,
                                              timeout=2.0)
                if reply.ok is not None]

    def ask(self, key: str, params: Mapping[str, str], *, timeout_s: float = ASK_TIMEOUT_S
            ) -> bytes:
        """The first reply within `timeout_s` (values may hold no ';' or '=': plain numbers
        do)."""
        selector = key + ("?" + ";".join(f"{k}={v}" for k, v in params.items())
                          if params else "")
        for reply in self.session.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            if reply.err is not None:
                payload = reply.err.payload.to_bytes()
                if payload == ZENOH_TIMEOUT:
                    raise QueryError(f"nobody answered {key} within {timeout_s:g} s")
                try:
                    refused = decode(payload, ErrorReply)
                except DecodeError:
                    refused = ErrorReply(error=payload.decode(errors="replace"))
                raise QueryError(refused.error, parameter=refused.parameter,
                                 allowed=refused.allowed, kind=refused.kind)
        raise QueryError(f"nobody answered {key} within {timeout_s:g} s")

    # --- Zenoh itself (for this module and the analysis service) -------------------------

    def declare_queryable(
        self, key: str, answer: Callable[[zenoh.Query], None]
    ) -> None:
        """A queryable whose handler errors are logged and answered, never fatal."""

        def guarded(query: zenoh.Query) -> None:
            try:
                answer(query)
            except QueryError as exc:  # bad parameters: said, with a rate limit on the log
                self.bad_input[key] += 1
                self.refusal(key, f"refused {shorten(str(query.selector))}: {shorten(exc, 400)}")
                query.reply_err(encode(exc.reply()))
            except Exception as exc:  # a service never dies of one bad query
                self.bad_input[key] += 1
                self.log.exception("query %s failed", shorten(str(query.selector)))
                query.reply_err(encode(ErrorReply(error=f"internal error: {shorten(exc)}",
                                                  parameter="", allowed="", kind="internal")))

        self._declared.append(self.session.declare_queryable(key, guarded))

    def _received(self, sample: zenoh.Sample, key: str, message_type: type[T]
                  ) -> Received[T] | None:
        """The sample as it arrived now; None (counted in `bad_input`, logged) if
        malformed."""
        received_s = self.clock.now_s()
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        payload = sample.payload.to_bytes()
        if message_type is bytes:
            return Received(cast(T, payload), received_s, attachment)
        try:
            return Received(decode(payload, message_type), received_s, attachment)
        except DecodeError as exc:
            self.bad_input[key] += 1
            self.refusal(key, f"malformed payload on {sample.key_expr} "
                              f"({self.bad_input[key]} so far): {shorten(exc)}")
            return None

    def declare_publisher(self, key: str) -> zenoh.Publisher:
        """A reliable publisher that blocks rather than drops under load."""
        publisher = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._declared.append(publisher)
        return publisher

    def undeclare_all(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session: nothing left to release
                self.log.debug("undeclare failed", exc_info=True)
        self._declared.clear()


class _PolledInbox(Generic[T]):
    def __init__(self, context: ServiceContext, key: str, message_type: type[T],
                 subscriber: zenoh.Subscriber[Any]) -> None:
        self._context, self._key, self._type = context, key, message_type
        self._subscriber = subscriber

    def all(self) -> list[Received[T]]:
        taken = []
        count = 0
        while (sample := self._subscriber.try_recv()) is not None:
            count += 1
            received = self._context._received(sample, self._key, self._type)
            if received is not None:
                taken.append(received)
        if count >= POLLED_CAPACITY:  # it was full: the session heard nothing meanwhile
            self._context.refusal(f"{self._key} full", (
                f"{self._key}: {count} samples waited to be taken, the inbox's capacity: "
                "this service's session heard nothing more until they were"))
        return taken

    def newest(self) -> Received[T] | None:
        return newest_of(self.all())


class _PushedInbox(Generic[T]):
    def __init__(self) -> None:
        self._queue: deque[Received[T]] = deque()

    def add(self, received: Received[T]) -> None:
        self._queue.append(received)

    def all(self) -> list[Received[T]]:
        # (deque's append and popleft are thread-safe: the callback appends meanwhile)
        return [self._queue.popleft() for _ in range(len(self._queue))]

    def newest(self) -> Received[T] | None:
        return newest_of(self.all())


def query_params(query: zenoh.Query) -> dict[str, str]:
    """A query's parameters as a dict (zenoh's stub types Parameters.__iter__ wrongly: it
    yields (name, value) pairs)."""
    return dict(cast(Iterable[tuple[str, str]], query.parameters))


# A service given a log file ($FIXLAB_LOG_FILE: `fixlab up` sets it) rotates it at this size,
# keeping this many old ones: the logs stay bounded whatever a flood of bad input does.
LOG_FILE_ENV = "FIXLAB_LOG_FILE"
LOG_MAX_BYTES = 10_000_000
LOG_BACKUPS = 3


def configure_logging(service: str, level: str = "INFO") -> logging.Logger:
    log_file = os.environ.get(LOG_FILE_ENV)
    handlers: list[logging.Handler] | None = None
    if log_file:
        handlers = [logging.handlers.RotatingFileHandler(
            log_file, maxBytes=LOG_MAX_BYTES, backupCount=LOG_BACKUPS, encoding="utf-8")]
    logging.basicConfig(
        level=level,
        format=f"%(asctime)s {service} %(levelname)s %(message)s",
        handlers=handlers,
    )
    zenoh.init_log_from_env_or("error")
    return logging.getLogger(f"fixlab.{service}")


def run_service(
    name: str,
    config: ServiceConfig,
    setup: Callable[[ServiceContext], None],
    *,
    mode: Mode = "client",
    log: logging.Logger | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Open the session, declare the liveliness token, run `setup`, serve until told to stop.

    `setup` declares the service's queryables, subscribers and publishers (through the
    context) and may start threads that watch `context.stop`. Returns the exit code.
    """
    log = log or logging.getLogger(f"fixlab.{name}")
    stop = stop or threading.Event()
    if mode == "client" and config.listen:
        # A listening service is a peer: messages to the other peers it learns of from the
        # router's gossip (vision -> head -> world) skip the router's hop.
        mode = "peer"
    _stop_on_signals(stop)
    keys = Keys(config.prefix)
    clock = ServiceClock(offset_s=config.clock_offset_s, drift_ppm=config.clock_drift_ppm)
    try:
        session = zenoh.open(zenoh_config(config, mode, name))
    except security.CertError as exc:
        log.error("%s", exc)
        return 1
    except zenoh.ZError as exc:
        where = ", ".join(config.listen if mode == "router" else config.connect)
        log.error("cannot open a Zenoh %s session on %s: %s", mode, where, exc)
        return 1
    context = ServiceContext(name=name, session=session, config=config, keys=keys, clock=clock,
                             stamper=Stamper(clock), log=log, stop=stop)
    token = None
    try:
        answer_config(context, keys, name, mode, config, context.details)
        setup(context)
        token = session.liveliness().declare_token(keys.alive(name))
        log.info("%s up (%s mode, prefix %r, clock offset %g s, drift %g ppm)", name, mode,
                 config.prefix, config.clock_offset_s, config.clock_drift_ppm)
        stop.wait()
        log.info("%s stopping", name)
    finally:
        stop.set()
        for stop_work in reversed(context._at_stop):
            try:
                stop_work()
            except Exception:
                log.exception("stopping %s failed", name)
        if token is not None:
            token.undeclare()
        context.undeclare_all()
        session.close()
    log.info("%s stopped cleanly", name)
    return 0


def config_record(name: str, mode: str, config: ServiceConfig, details: dict[str, Any]
                  ) -> dict[str, Any]:
    """What `config/<service>` answers, and what a session records of each service."""
    return {"service": name, "mode": mode, "config": msgspec.to_builtins(config),
            "details": details}


def answer_config(bus: Bus, keys: Keys, name: str, mode: str, config: ServiceConfig,
                  details: dict[str, Any]) -> None:
    """Answer `config/<name>` with the service's config_record (on its own key: a query
    for config/* gets one reply per service, which the recorder records per session);
    `details` is read at each query (what the service chose at start-up goes in later)."""
    def answer(params: Mapping[str, str]) -> str:
        only(params, ())
        return json.dumps(config_record(name, mode, config, details))

    bus.answer(keys.config(name), answer)


def _stop_on_signals(stop: threading.Event) -> None:
    if threading.current_thread() is not threading.main_thread():
        return  # signal handlers can only be set from the main thread (e.g. in tests)

    def handler(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def service_parser(
    name: str,
    description: str,
    extra_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> argparse.ArgumentParser:
    """The argument parser of one service: the common flags and the service's own."""
    parser = argparse.ArgumentParser(prog=f"fixlab service {name}", description=description)
    add_common_arguments(parser)
    if extra_arguments:
        extra_arguments(parser)
    return parser


def service_main(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    main: Callable[[ServiceConfig, logging.Logger], int],
) -> int:
    """Parse the flags, configure logging, and call the service's `main`."""
    args = parser.parse_args(argv)
    name = parser.prog.rsplit(" ", 1)[-1]
    log = configure_logging(name, args.log_level)
    try:
        config = config_from_args(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    return main(config, log)
