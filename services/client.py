"""Client-side Zenoh helpers for the CLI and the tests: connect, query, watch liveliness."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass

import zenoh

from protocol.codec import DecodeError, decode
from protocol.keys import Keys
from protocol.messages import ErrorReply
from services import security


class NoRouter(ConnectionError):
    """No Zenoh router answers at the endpoint."""


def client_config(endpoint: str, *, timeout_ms: int = 0,
                  identity: security.Identity | None = None) -> zenoh.Config:
    """A client's configuration; a `tls/` endpoint is dialed with mutual TLS as `identity`
    (default: `admin` from $FIXLAB_HOME/certs, the command line's identity)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if endpoint.startswith("tls/"):
        identity = identity or security.Identity.in_folder(security.default_certs_dir(),
                                                           security.ADMIN)
        conf.insert_json5("transport/link/tls",
                          json.dumps(security.tls_settings(identity, listen=False)))
    if timeout_ms:
        conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    return conf


def open_client(endpoint: str, *, timeout_s: float = 0.0,
                identity: security.Identity | None = None) -> zenoh.Session:
    """A client session on the router at `endpoint`, retrying for up to timeout_s (a
    `tls/` endpoint as `identity`, see client_config)."""
    deadline = time.monotonic() + timeout_s
    conf = client_config(endpoint, identity=identity)  # CertError: no use retrying
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise NoRouter(f"no Zenoh router answers at {endpoint}") from exc
            time.sleep(0.1)


@dataclass(frozen=True, slots=True)
class Answer:
    """One reply to a query: `ok` (the payload) or `error` (the reply_err payload)."""

    key: str | None
    ok: bytes | None
    error: bytes | None


def error_reply(payload: bytes | None) -> ErrorReply:
    """What a `reply_err` said, typed: its ErrorReply (a payload that is none is read as
    a refusal whose message is the raw text; no payload, as "no answer")."""
    if payload is None:
        return ErrorReply(error="no answer")
    try:
        return decode(payload, ErrorReply)
    except DecodeError:
        return ErrorReply(error=payload.decode(errors="replace"))


def error_text(payload: bytes | None) -> str:
    """What a `reply_err` said: its ErrorReply's message, or its raw text."""
    return error_reply(payload).error


def query(session: zenoh.Session, selector: str, *, timeout_s: float = 2.0) -> list[Answer]:
    """All replies to `selector` within timeout_s (an empty list: nobody answered)."""
    answers = []
    for reply in session.get(selector, timeout=timeout_s):
        if reply.ok is not None:
            answers.append(Answer(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), None))
        elif reply.err is not None:
            answers.append(Answer(None, None, reply.err.payload.to_bytes()))
    return answers


def alive_services(session: zenoh.Session, keys: Keys, *, timeout_s: float = 1.0) -> set[str]:
    """The services whose liveliness tokens exist now."""
    alive = set()
    for reply in session.liveliness().get(keys.alive_all, timeout=timeout_s):
        if reply.ok is not None:
            alive.add(keys.service_of_alive_key(str(reply.ok.key_expr)))
    return alive


class AliveWatcher:
    """Follows the liveliness tokens of a lab as they come and go."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._keys = keys
        self._alive: set[str] = set()
        self._changed = threading.Condition()
        self._subscriber = session.liveliness().declare_subscriber(
            keys.alive_all, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        name = self._keys.service_of_alive_key(str(sample.key_expr))
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
            else:
                self._alive.discard(name)
            self._changed.notify_all()

    @property
    def alive(self) -> set[str]:
        with self._changed:
            return set(self._alive)

    def wait_for(self, names: Iterable[str], timeout_s: float) -> set[str]:
        """Wait until every name is alive; return those still missing after timeout_s."""
        wanted = set(names)
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not wanted <= self._alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
            return wanted - self._alive

    def close(self) -> None:
        self._subscriber.undeclare()
