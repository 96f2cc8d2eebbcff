"""The recorder service: one MCAP file per session, of everything under the prefix.

`<prefix>/recorder/start?name=N;experiment=JSON[;frames=n]` opens a session (and records
every service's configuration, asked on `<prefix>/config/*`); `<prefix>/recorder/stop?
outcome=completed|failed|aborted[;reason=...]` closes it; `<prefix>/recorder/sessions`
lists them. While a session is open, a subscriber on `<prefix>/**` (and one on the camera
fields, when the session asks for them) hands every sample (its payload, attachment, Zenoh
HLC timestamp and receive time) to a writer thread (services/recorder/store.py). Gaps
A write that fails (the disk is full) ends the session as failed, with the reason; the
recorder goes on serving.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import msgspec
import zenoh

from protocol.codec import encode
from protocol.config import ServiceConfig
from protocol.messages import ErrorReply, SessionInfo
from services.lab import fixlab_home
from services.recorder.core import SessionBook
from services.recorder.store import SessionWriter, list_sessions, open_session, sessions_dir
from services.runner import (
    ServiceContext,
    query_params,
    run_service,
    service_main,
    service_parser,
)

NAME = "recorder"
FLUSH_EVERY_S = 0.5  # a SIGKILL loses at most this much (and the chunk in progress)
QUEUE_MESSAGES = 200_000


@dataclass(frozen=True, slots=True)
class _Sample:
    key: str
    payload: bytes
    attachment: bytes | None
    hlc: str | None
    received_s: float


class _Session:
    def __init__(self, writer: SessionWriter, info: SessionInfo, book: SessionBook,
                 started: float) -> None:
        self.writer = writer
        self.info = info
        self.book = book
        self.started = started
        self.samples: queue.Queue[_Sample | None] = queue.Queue(maxsize=QUEUE_MESSAGES)
        self.failure: str | None = None
        self.thread: threading.Thread | None = None


class Recorder:
    def __init__(self, context: ServiceContext, folder: Path) -> None:
        self.context = context
        self.folder = folder
        self._lock = threading.Lock()
        self._session: _Session | None = None
        keys = context.keys
        context.declare_queryable(keys.recorder_start, self._on_start)
        context.declare_queryable(keys.recorder_stop, self._on_stop)
        context.declare_queryable(keys.recorder_sessions, self._on_sessions)
        # Subscribed only while a session records (nothing flows to an idle recorder); camera
        # fields, on a key `**` does not match, only when the session asks for them.
        self._subscribers: list[zenoh.Subscriber[None]] = []
        context.at_stop(self._shutdown)

    # --- samples ------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        session = self._session
        if session is None:
            return
        received_s = self.context.clock.now_s()
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        item = _Sample(str(sample.key_expr), sample.payload.to_bytes(), attachment,
                       str(sample.timestamp) if sample.timestamp is not None else None,
                       received_s)
        try:  # back-pressure: a slow disk makes reliable publishers wait, not drop
            session.samples.put(item, timeout=1.0)
        except queue.Full:
            session.book.gaps[item.key] += 1  # lost here: it counts as a gap

    def _write(self, session: _Session) -> None:
        """The writer thread: record samples until the end-of-session marker, handing a
        chunk to the OS every FLUSH_EVERY_S."""
        last_flush = time.monotonic()
        while True:
            try:
                item = session.samples.get(timeout=0.1)
            except queue.Empty:
                if self._session is not session:
                    return  # closed, and everything before its end is written
            else:
                if item is None:
                    return
                self._record(session, item)
            if time.monotonic() - last_flush > FLUSH_EVERY_S:
                self._flush(session)
                last_flush = time.monotonic()

    def _record(self, session: _Session, item: _Sample) -> None:
        if session.failure is not None:
            return  # drain after a failure
        writer = session.writer
        try:
            writer.record(session.book, item.key, item.payload, item.attachment,
                          item.received_s, item.hlc)
        except OSError as exc:
            self._fail(session, f"writing {writer.path} failed: {exc.strerror or exc}")

    def _flush(self, session: _Session) -> None:
        try:
            session.writer.flush()
        except OSError as exc:
            self._fail(session, f"writing {session.writer.path} failed: {exc.strerror or exc}")

    def _fail(self, session: _Session, reason: str) -> None:
        if session.failure is None:
            session.failure = reason
            self.context.log.error("session %s failed: %s", session.info.name, reason)

    # --- queries ------------------------------------------------------------------------

    def _reply_error(self, query: zenoh.Query, message: str) -> None:
        self.context.log.warning("%s: %s", query.selector, message)
        query.reply_err(encode(ErrorReply(error=message)))

    def _on_start(self, query: zenoh.Query) -> None:
        params = query_params(query)
        try:
            experiment = json.loads(params.get("experiment", "{}"))
            frames = int(params.get("frames", "0"))
            if not isinstance(experiment, dict) or frames < 0:
                raise ValueError
        except ValueError:
            self._reply_error(query, "experiment must be a JSON object and frames a whole "
                              "number >= 0 (0 none, 1 all, n every n-th)")
            return
        with self._lock:
            if self._session is not None:
                self._reply_error(query, f"a session is recording: {self._session.info.name}")
                return
            try:
                writer, info = open_session(self.folder, self.context.keys,
                                            params.get("name", "session"), experiment, frames)
            except FileExistsError as exc:
                self._reply_error(query, str(exc))
                return
            except OSError as exc:
                self._reply_error(query, f"cannot create {exc.filename or self.folder}: "
                                  f"{exc.strerror or exc}")
                return
            self._record_configs(writer)
            session = _Session(writer, info, SessionBook(self.context.keys, frames=frames),
                               time.monotonic())
            session.thread = threading.Thread(target=self._write, args=(session,),
                                              name="writer", daemon=True)
            session.thread.start()
            self._session = session
            zs = self.context.session
            self._subscribers = [zs.declare_subscriber(self.context.keys.all, self._on_sample)]
            if frames:
                self._subscribers.append(zs.declare_subscriber(self.context.keys.world_field,
                                                               self._on_sample))
        self.context.log.info("session %s started (%s)", info.name, info.path)
        query.reply(self.context.keys.recorder_start, encode(info))

    def _record_configs(self, writer: SessionWriter) -> None:
        for reply in self.context.session.get(self.context.keys.config_all,
                                              target=zenoh.QueryTarget.ALL, timeout=2.0):
            if reply.ok is None:
                continue
            try:
                config = json.loads(reply.ok.payload.to_bytes())
                writer.add_config(str(config.get("service")), config)
            except (ValueError, AttributeError):
                self.context.log.warning("unreadable configuration from %s", reply.ok.key_expr)

    def _on_stop(self, query: zenoh.Query) -> None:
        outcome = query.parameters.get("outcome") or "completed"
        if outcome not in ("completed", "failed", "aborted"):
            self._reply_error(query, f"outcome={outcome}: completed, failed or aborted")
            return
        info = self.close(outcome, query.parameters.get("reason") or "")
        if info is None:
            self._reply_error(query, "no session is recording")
            return
        query.reply(self.context.keys.recorder_stop, encode(info))

    def close(self, outcome: str, reason: str) -> SessionInfo | None:
        with self._lock:
            session, self._session = self._session, None
            subscribers, self._subscribers = self._subscribers, []
        if session is None:
            return None
        for subscriber in subscribers:
            subscriber.undeclare()
        session.samples.put(None)
        if session.thread is not None:
            session.thread.join()
        book = session.book
        if session.failure is not None:
            outcome, reason = "failed", session.failure
        info = msgspec.structs.replace(
            session.info, state=outcome, reason=reason,
            duration_s=time.monotonic() - session.started, message_counts=dict(book.counts),
            gaps={k: v for k, v in book.gaps.items() if v})
        try:
            session.writer.close(info)
        except OSError as exc:
            info = msgspec.structs.replace(info, state="failed",
                                           reason=f"closing the file failed: {exc}")
        gaps = sum(info.gaps.values())
        self.context.log.info("session %s %s: %d messages, %d gaps%s", info.name, info.state,
                              sum(info.message_counts.values()), gaps,
                              f" ({reason})" if reason else "")
        return info

    def _on_sessions(self, query: zenoh.Query) -> None:
        listed = list_sessions(self.folder)
        current = self._session
        if current is not None:
            listed = [s for s in listed if s.name != current.info.name] + [current.info]
        query.reply(self.context.keys.recorder_sessions, msgspec.json.encode(listed))

    def _shutdown(self) -> None:
        if self._session is not None:
            self.close("aborted", "the recorder was stopped")


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Record sessions until SIGTERM/SIGINT."""
    folder = sessions_dir(fixlab_home())

    def setup(context: ServiceContext) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        context.details.update(sessions_dir=str(folder))
        Recorder(context, folder)
        log.info("sessions in %s", folder)

    return run_service(NAME, config, setup, log=log)


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
