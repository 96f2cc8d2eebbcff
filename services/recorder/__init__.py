"""The recorder service: one MCAP file per session, of everything under the prefix.

`<prefix>/recorder/start?name=N;experiment=JSON[;frames=n][;client=ID]` opens a session
(and records every service's configuration, asked on `<prefix>/config/*`);
`<prefix>/recorder/stop?outcome=completed|failed|aborted[;reason=...][;name=N]` closes it;
`<prefix>/recorder/sessions` lists them. While a session is open, a subscriber on
`<prefix>/**` (and one on the camera fields, when the session asks for them) hands every
sample (its payload, attachment, Zenoh HLC timestamp and receive time) to a writer thread
(services/recorder/store.py).

A session never stays open by accident: a watchdog ends it as failed, with the reason, when
a write fails (the disk is full), when nothing arrives under the prefix for
`[recorder] idle_close_s` (the router or the lab went away), or when the client that
started it with `client=ID` lets go of its `recorder/client/ID` liveliness token (it died).
Every opening and ending is published on `<prefix>/recorder/status` (SessionInfo). The
recorder goes on serving.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import msgspec
import zenoh

from protocol.codec import DecodeError, decode, encode
from protocol.config import ServiceConfig
from protocol.messages import SessionInfo, SessionTiming
from services.bus import Declared, Sample
from services.home import fixlab_home
from services.params import QueryError, whole
from services.params import only as only_params
from services.recorder.core import (
    CLIENT_ID,
    SessionBook,
    sender_stamp,
    session_end,
    why_close,
)
from services.recorder.store import (
    SessionWriter,
    describe_os_error,
    list_sessions,
    open_session,
    sessions_dir,
)
from services.runner import (
    ServiceContext,
    query_params,
    run_service,
    service_main,
    service_parser,
)
from services.session_fetch import Checksums, answer_fetch

NAME = "recorder"
FLUSH_EVERY_S = 0.5  # a SIGKILL loses at most this much (and the chunk in progress)
QUEUE_MESSAGES = 200_000
WATCH_EVERY_S = 0.25
ENDED_KEPT = 200  # ended sessions remembered for `recorder/stop?name=`


class _Session:
    def __init__(self, writer: SessionWriter, info: SessionInfo, book: SessionBook,
                 started: float, client: str | None) -> None:
        self.writer = writer
        self.info = info
        self.book = book
        self.started = started
        self.last_data = started  # monotonic: when the last sample of the lab arrived
        self.client = client
        self.client_gone = False
        self.samples: queue.Queue[Sample | None] = queue.Queue(maxsize=QUEUE_MESSAGES)
        self.failure: str | None = None
        self.thread: threading.Thread | None = None


class Recorder:
    def __init__(self, context: ServiceContext, folder: Path, idle_close_s: float) -> None:
        self.context = context
        self.folder = folder
        self.idle_close_s = idle_close_s
        self._lock = threading.Lock()
        self._session: _Session | None = None
        self._ended: dict[str, SessionInfo] = {}
        keys = context.keys
        # The recorder's own keys are recorded but are not the lab's data.
        self._own = keys.recorder_status.rsplit("/", 1)[0] + "/"
        context.answer(keys.recorder_start, self._on_start)
        context.answer(keys.recorder_stop, self._on_stop)
        context.answer(keys.recorder_sessions, self._on_sessions)
        self._checksums = Checksums()
        context.declare_queryable(keys.recorder_fetch, self._on_fetch)
        self._clients = context.watch_liveliness(keys.recorder_client_all, self._on_client)
        # Tapped only while a session records (nothing flows to an idle recorder); camera
        # fields, on a key `**` does not match, only when the session asks for them.
        self._subscribers: list[Declared] = []
        self._watchdog = threading.Thread(target=self._watch, name="watchdog", daemon=True)
        self._watchdog.start()
        context.at_stop(self._shutdown)

    # --- samples ------------------------------------------------------------------------

    def _on_sample(self, item: Sample) -> None:
        session = self._session
        if session is None:
            return
        if not item.key.startswith(self._own):
            session.last_data = time.monotonic()
        try:  # back-pressure: a slow disk makes reliable publishers wait, not drop
            session.samples.put(item, timeout=1.0)
        except queue.Full:  # lost here: a gap (one with a sequence number shows as one)
            if sender_stamp(item.payload)[1] is None:
                session.book.gaps[item.key] += 1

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

    def _record(self, session: _Session, item: Sample) -> None:
        if session.failure is not None:
            return  # drain after a failure
        writer = session.writer
        try:
            writer.record(session.book, item.key, item.payload, item.attachment,
                          item.received_s, item.hlc)
        except OSError as exc:
            self._fail(session, f"writing {writer.path.name} failed: {describe_os_error(exc)}")

    def _flush(self, session: _Session) -> None:
        try:
            session.writer.flush()
        except OSError as exc:
            self._fail(session, f"writing {session.writer.path.name} failed: "
                       f"{describe_os_error(exc)}")

    def _fail(self, session: _Session, reason: str) -> None:
        if session.failure is None:
            session.failure = reason  # the watchdog ends the session
            self.context.log.error("session %s failed: %s", session.info.name, reason)

    # --- the watchdog -------------------------------------------------------------------

    def _watch(self) -> None:
        while not self.context.stop.wait(WATCH_EVERY_S):
            session = self._session
            if session is None:
                continue
            reason = why_close(now_s=time.monotonic(), last_data_s=session.last_data,
                               idle_close_s=self.idle_close_s, failure=session.failure,
                               client_gone=session.client_gone)
            if reason is not None:
                self.context.log.error("closing session %s: %s", session.info.name, reason)
                self.close("failed", reason, only=session)

    def _on_client(self, key: str, alive: bool) -> None:
        session = self._session
        if (not alive and session is not None and session.client is not None
                and key == self.context.keys.recorder_client(session.client)):
            session.client_gone = True

    # --- queries (a refusal is a QueryError: the runner answers and logs it) --------------

    def _token_seen(self, key: str, wait_s: float = 2.0) -> bool:
        """Whether a client's liveliness token is here, waiting up to wait_s for it: a
        client declares it just before it asks, and on a loaded machine the declaration can
        reach this process after the query does."""
        deadline = time.monotonic() + wait_s
        while not self.context.is_alive(key):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return True

    def _on_start(self, params: Mapping[str, str]) -> SessionInfo:
        only_params(params, ("name", "experiment", "frames", "client"))
        try:
            experiment = json.loads(params.get("experiment", "{}"))
            frames = whole(params, "frames", within=(0, 10**6)) if "frames" in params else 0
            if not isinstance(experiment, dict) or frames < 0:
                raise ValueError
        except ValueError:
            raise QueryError("experiment must be a JSON object and frames a whole number >= 0 "
                             "(0 none, 1 all, n every n-th)") from None
        client = params.get("client")
        if client is not None:
            if not CLIENT_ID.fullmatch(client):
                raise QueryError("client must be 1-80 of A-Z a-z 0-9 . _ -")
            if not self._token_seen(self.context.keys.recorder_client(client)):
                raise QueryError(f"client={client}: declare the liveliness token "
                                 f"{self.context.keys.recorder_client(client)} first")
        with self._lock:
            current = self._session
            if current is not None:
                name = current.info.name
                raise QueryError(f"a session is recording: {name} (for "
                                 f"{time.monotonic() - current.started:.0f} s); close it "
                                 f"with `fixlab sessions --close {name}`", kind="busy")
            try:
                writer, info = open_session(self.folder, self.context.keys,
                                            params.get("name", "session"), experiment, frames)
            except FileExistsError as exc:
                raise QueryError(str(exc)) from None
            except OSError as exc:
                raise QueryError(f"cannot create {exc.filename or self.folder}: "
                                 f"{exc.strerror or exc}") from None
            self._record_configs(writer)
            session = _Session(writer, info, SessionBook(self.context.keys, frames=frames),
                               time.monotonic(), client)
            session.thread = threading.Thread(target=self._write, args=(session,),
                                              name="writer", daemon=True)
            session.thread.start()
            self._session = session
            tap = self.context.tap
            self._subscribers = [tap(self.context.keys.all, self._on_sample)]
            if frames:
                self._subscribers.append(tap(self.context.keys.world_field, self._on_sample))
        self.context.log.info("session %s started (%s)", info.name, info.path)
        self.context.publish(self.context.keys.recorder_status, info)
        return info

    def _record_configs(self, writer: SessionWriter) -> None:
        for reply in self.context.ask_all(self.context.keys.config_all):
            try:
                config = json.loads(reply.payload)
                writer.add_config(str(config.get("service")), config)
            except (ValueError, AttributeError):
                self.context.log.warning("unreadable configuration from %s", reply.key)

    def _on_stop(self, params: Mapping[str, str]) -> SessionInfo:
        only_params(params, ("outcome", "reason", "name", "timing"))
        outcome = params.get("outcome") or "completed"
        if outcome not in ("completed", "failed", "aborted"):
            raise QueryError(f"outcome={outcome}: completed, failed or aborted",
                             parameter="outcome", allowed="completed | failed | aborted")
        timing = None
        if params.get("timing"):
            try:
                timing = decode(params["timing"].encode(), SessionTiming)
            except DecodeError as exc:
                raise QueryError(f"timing: not a SessionTiming ({exc})", parameter="timing",
                                 allowed="SessionTiming as JSON") from exc
        name = params.get("name")
        current = self._session
        if name is not None and (current is None or current.info.name != name):
            raise QueryError(self._not_recording(name, current))
        info = self.close(outcome, params.get("reason") or "",
                          only=current if name is not None else None, timing=timing)
        if info is None:
            raise QueryError("no session is recording" if name is None
                             else self._not_recording(name, None))
        return info

    def _not_recording(self, name: str, current: _Session | None) -> str:
        """Why `name` cannot be stopped: how it ended, or that there is no such session."""
        ended = self._ended.get(name) or next(
            (s for s in list_sessions(self.folder) if s.name == name), None)
        now = f" (recording now: {current.info.name})" if current is not None else ""
        if ended is None:
            return f"no session {name}{now}"
        how = f"{ended.state} ({ended.reason})" if ended.reason else ended.state
        return f"session {name} already ended: {how}{now}"

    def close(self, outcome: str, reason: str, *, only: _Session | None = None,
              timing: SessionTiming | None = None) -> SessionInfo | None:
        """End the open session (only if it is still `only`, when given), write its file
        (with the run's `timing`, when its client gave it) and summary, and say so on
        recorder/status; None when there was none to end."""
        with self._lock:
            session = self._session
            if session is None or (only is not None and session is not only):
                return None
            self._session = None
            subscribers, self._subscribers = self._subscribers, []
        for subscriber in subscribers:
            subscriber.undeclare()
        session.samples.put(None)
        if session.thread is not None:
            session.thread.join()
        info = session_end(session.info, session.book, outcome=outcome, reason=reason,
                           duration_s=time.monotonic() - session.started,
                           failure=session.failure)
        try:
            info = session.writer.close(info, timing)
        except OSError as exc:  # not even the reserved summary could be written
            info = msgspec.structs.replace(
                info, state="failed", reason=f"{reason + '; ' if reason else ''}writing the "
                f"summary failed: {describe_os_error(exc)}")
            self.context.log.error("session %s: %s", info.name, info.reason)
        self._ended[info.name] = info
        while len(self._ended) > ENDED_KEPT:
            self._ended.pop(next(iter(self._ended)))
        gaps = sum(info.gaps.values())
        resets = sum(info.seq_resets.values())
        self.context.log.info("session %s %s: %d messages, %d gaps, %d sequence resets%s",
                              info.name, info.state, sum(info.message_counts.values()), gaps,
                              resets, f" ({info.reason})" if info.reason else "")
        try:
            self.context.publish(self.context.keys.recorder_status, info)
        except Exception as exc:  # (any transport's failure) the session is closed and kept
            self.context.log.warning("could not publish the end of %s: %s", info.name, exc)
        return info

    def _on_sessions(self, params: Mapping[str, str]) -> bytes:
        only_params(params, ())
        listed = list_sessions(self.folder)
        current = self._session
        if current is not None:
            live = msgspec.structs.replace(
                current.info, duration_s=time.monotonic() - current.started,
                **current.book.tallies())
            listed = [s for s in listed if s.name != current.info.name] + [live]
        return msgspec.json.encode(listed)

    def _on_fetch(self, query: zenoh.Query) -> None:
        current = self._session
        data, chunk = answer_fetch(self.folder, query_params(query), self._checksums,
                                   recording=current.info.name if current else None)
        query.reply(self.context.keys.recorder_fetch, data, attachment=encode(chunk))

    def _shutdown(self) -> None:
        self._watchdog.join()  # context.stop is set: it ends within WATCH_EVERY_S
        if self._session is not None:
            self.close("aborted", "the recorder was stopped")
        self._clients.undeclare()


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Record sessions until SIGTERM/SIGINT."""
    folder = sessions_dir(fixlab_home())

    def setup(context: ServiceContext) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        context.details.update(sessions_dir=str(folder))
        Recorder(context, folder, config.recorder.idle_close_s)
        log.info("sessions in %s", folder)

    return run_service(NAME, config, setup, log=log)


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
