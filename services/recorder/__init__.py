"""The recorder service: one MCAP file per session, of everything under the prefix.

`<prefix>/recorder/start?name=N;experiment=JSON[;frames=n][;client=ID]` opens a session
(and records every service's configuration, asked on `<prefix>/config/*`);
`<prefix>/recorder/stop?outcome=completed|failed|aborted[;reason=...][;name=N]` closes it;
`<prefix>/recorder/sessions` lists them. While a session is open, a subscriber on
`<prefix>/**` (and one on the camera fields, when the session asks for them) hands every
sample (its payload, attachment, Zenoh HLC timestamp and receive time) to a writer thread
(services/recorder/store.py).

A session never stays open by accident: a watchdog ends it as failed, with the reason, when
a write fails (the disk is full), when the recorder's own link to the router closes (Zenoh's
transport event: the router went away, or closed the link to a recorder held up), when the
writer fell behind and samples were dropped (counted), when nothing arrives under the prefix
for `[recorder] idle_close_s`, or when the client that started it with `client=ID` lets go
of its `recorder/client/ID` liveliness token (it died).

The taps are drained on threads of the recorder's own (services.bus.Drain) and hand each
sample to the writer's queue without waiting: a recorder held up (a slow disk, a loaded
machine) never holds up its session's receiving thread, which made the router stall the
whole lab and then close the recorder's link.
Every opening and ending is published on `<prefix>/recorder/status` (SessionInfo). The
recorder goes on serving.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from protocol.codec import encode
from protocol.config import ServiceConfig
from services.bus import Sample, watch_router_links
from services.home import fixlab_home
from services.recorder.core import sender_stamp
from services.recorder.recording import Recording, SessionRecorder
from services.recorder.store import sessions_dir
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
# ... and bytes: 28 s of camera fields (18 MB/s) behind, at most.
QUEUE_BYTES = 512 * 2**20
WATCH_EVERY_S = 0.25
HELD_UP_S = 1.0  # a watchdog that woke this late: the recorder itself was held up


class Recorder(SessionRecorder):
    """The recorder's behaviour (services.recorder.recording) on Zenoh: samples go through
    a queue to a writer thread, a watchdog ends a session that must end, and recorded files
    are served on recorder/fetch."""

    def __init__(self, context: ServiceContext, folder: Path, idle_close_s: float) -> None:
        super().__init__(context, context.keys, folder, now_s=time.monotonic,
                         log=context.log, idle_close_s=idle_close_s)
        self.context = context
        self._queues: dict[int, queue.Queue[Sample | None]] = {}
        self._queued_bytes: dict[int, int] = {}  # per session, waiting for its writer
        self._bytes_lock = threading.Lock()
        self._writers: dict[int, threading.Thread] = {}
        self._checksums = Checksums()
        context.declare_queryable(context.keys.recorder_fetch, self._on_fetch)
        self._links = watch_router_links(context.session, self._on_link_lost)
        self._watchdog = threading.Thread(target=self._watch, name="watchdog", daemon=True)
        self._watchdog.start()
        context.at_stop(self._shutdown)

    def began(self, session: Recording) -> None:
        samples: queue.Queue[Sample | None] = queue.Queue(maxsize=QUEUE_MESSAGES)
        self._queues[id(session)] = samples
        self._queued_bytes[id(session)] = 0
        writer = threading.Thread(target=self._write, args=(session, samples), name="writer",
                                  daemon=True)
        self._writers[id(session)] = writer
        writer.start()

    def accept(self, session: Recording, sample: Sample) -> None:
        # Never waits: a tap that waited would hold up this session's receiving thread,
        # and the router the lab. A full queue drops, counted: the session fails with it.
        size = len(sample.payload)
        try:
            with self._bytes_lock:
                if self._queued_bytes[id(session)] + size > QUEUE_BYTES:
                    raise queue.Full
                self._queues[id(session)].put_nowait(sample)
                self._queued_bytes[id(session)] += size
        except queue.Full:
            session.dropped += 1
            if sender_stamp(sample.payload)[1] is None:  # (with one, it shows as a gap)
                session.book.gaps[sample.key] += 1
        except KeyError:
            pass  # (closed between the tap's call and here)

    def _on_link_lost(self, at_utc: str) -> None:
        self.log.error("the link to the router closed at %s", at_utc)
        self.link_lost(at_utc)

    def drain(self, session: Recording) -> None:
        samples = self._queues.pop(id(session))
        samples.put(None)
        self._writers.pop(id(session)).join()
        with self._bytes_lock:
            del self._queued_bytes[id(session)]

    def token_seen(self, key: str, wait_s: float = 2.0) -> bool:
        """Waiting up to wait_s for the token: a client declares it just before it asks,
        and on a loaded machine the declaration can reach this process after the query."""
        deadline = time.monotonic() + wait_s
        while not self.context.is_alive(key):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return True

    def _write(self, session: Recording, samples: queue.Queue[Sample | None]) -> None:
        """The writer thread: record samples until the end-of-session marker, handing a
        chunk to the OS every FLUSH_EVERY_S."""
        last_flush = time.monotonic()
        while True:
            try:
                item = samples.get(timeout=0.1)
            except queue.Empty:
                pass
            else:
                if item is None:
                    session.write_held(self.log)  # (drain's promise)
                    return
                with self._bytes_lock:
                    self._queued_bytes[id(session)] -= len(item.payload)
                session.write(item, self.log)
            if time.monotonic() - last_flush > FLUSH_EVERY_S:
                session.flush(self.log)
                last_flush = time.monotonic()

    def _watch(self) -> None:
        woke_s = time.monotonic()
        while not self.context.stop.wait(WATCH_EVERY_S):
            now_s = time.monotonic()
            held_s, woke_s = now_s - woke_s - WATCH_EVERY_S, now_s
            if held_s > HELD_UP_S:  # (its link's fate, if the router closed it, comes next)
                self.log.warning("the recorder was held up for %.1f s", held_s)
                self.held_up(held_s)
            self.check()

    def _on_fetch(self, query: zenoh.Query) -> None:
        current = self.session
        data, chunk = answer_fetch(self.folder, query_params(query), self._checksums,
                                   recording=current.info.name if current else None)
        query.reply(self.context.keys.recorder_fetch, data, attachment=encode(chunk))

    def _shutdown(self) -> None:
        self._watchdog.join()  # context.stop is set: it ends within WATCH_EVERY_S
        self._links.undeclare()
        if self.session is not None:
            self.close("aborted", "the recorder was stopped")
        self.undeclare()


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
