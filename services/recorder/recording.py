"""The recorder's behaviour over a Bus, the same in both engines: what `recorder/start`,
`recorder/stop` and `recorder/sessions` answer, what a session keeps of each sample, how it
closes, and when it must end unasked (services.recorder.core.why_close).

SessionRecorder writes each sample as it is heard (the virtual engine, on its time line);
the live recorder (services.recorder.Recorder) hands samples to a writer thread and runs
the watchdog, overriding only the hooks that say so.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Mapping
from pathlib import Path

import msgspec

from protocol.codec import DecodeError, decode
from protocol.keys import Keys
from protocol.messages import SessionInfo, SessionTiming
from services.bus import Bus, Declared, Sample
from services.params import QueryError, whole
from services.params import only as only_params
from services.recorder.core import SessionBook, client_problem, session_end, why_close
from services.recorder.store import (
    SessionWriter,
    describe_os_error,
    list_sessions,
    open_session,
)

ENDED_KEPT = 200  # ended sessions remembered for `recorder/stop?name=`
# Samples a session holds before it writes them (Recording.write), and the size of one
# written at once with those before it (a camera field is ~300 kB): at most ~16 MB held.
HELD_SAMPLES = 1000
LARGE_SAMPLE_BYTES = 16 * 1024


class Recording:
    """One open session: its file, its book, who holds it, and how it is going.

    Samples are held and written HELD_SAMPLES at a time (write_held): a write per sample
    ran with the CPU's caches cold between two of the lab's steps (a virtual run: 16 ms per
    lab-second, against 11 in batches). No
    byte reaches the disk later for it (a chunk goes to the OS only when it is finished, and
    flush() writes what is held first); the book counts a sample when it is written, so a
    listing of the open session (`recorder/sessions`) may not count the last ones yet."""

    def __init__(self, writer: SessionWriter, info: SessionInfo, book: SessionBook,
                 started_s: float, client: str | None) -> None:
        self.writer = writer
        self.info = info
        self.book = book
        self.started_s = started_s
        self.last_data_s = started_s  # when the last sample of the lab arrived
        self.client = client
        self.client_gone_s: float | None = None  # since when its token is gone
        self.link_lost_at: str | None = None  # when the recorder's link to the router closed
        self.dropped = 0  # samples the recorder could not keep up with
        self.failure: str | None = None  # the first write that failed: the session ends
        self._held: list[Sample] = []

    def write(self, sample: Sample, log: logging.Logger) -> None:
        if self.failure is not None:
            return  # drain after a failure
        held = self._held
        held.append(sample)
        if len(held) >= HELD_SAMPLES or len(sample.payload) >= LARGE_SAMPLE_BYTES:
            self.write_held(log)

    def write_held(self, log: logging.Logger) -> None:
        """Record the samples held, in their order (after a failed write, none more)."""
        held, self._held = self._held, []
        if not held or self.failure is not None:
            return
        try:
            self.writer.record_all(self.book, held)
        except OSError as exc:
            self.fail(f"writing {self.writer.path.name} failed: {describe_os_error(exc)}", log)

    def flush(self, log: logging.Logger) -> None:
        self.write_held(log)
        try:
            self.writer.flush()
        except OSError as exc:
            self.fail(f"writing {self.writer.path.name} failed: {describe_os_error(exc)}", log)

    def fail(self, reason: str, log: logging.Logger) -> None:
        if self.failure is None:
            self.failure = reason
            log.error("session %s failed: %s", self.info.name, reason)

    def close(self, outcome: str, reason: str, now_s: float, timing: SessionTiming | None,
              log: logging.Logger) -> SessionInfo:
        """Write the file's end (with the run's `timing`, when its client gave it) and
        summary: what the session says of itself."""
        self.write_held(log)  # (counted in the book before it says its tallies)
        info = session_end(self.info, self.book, outcome=outcome, reason=reason,
                           duration_s=now_s - self.started_s, failure=self.failure)
        try:
            return self.writer.close(info, timing)
        except OSError as exc:  # not even the reserved summary could be written
            info = msgspec.structs.replace(
                info, state="failed", reason=f"{reason + '; ' if reason else ''}writing the "
                f"summary failed: {describe_os_error(exc)}")
            log.error("session %s: %s", info.name, info.reason)
            return info


class SessionRecorder:
    """Sessions of everything under the prefix, over `bus`, into `folder`; `now_s` is the
    time line durations and timeouts are measured on (monotonic live, the scheduler's in
    virtual time)."""

    def __init__(self, bus: Bus, keys: Keys, folder: Path, *, now_s: Callable[[], float],
                 log: logging.Logger, idle_close_s: float) -> None:
        self.bus, self.keys, self.folder = bus, keys, folder
        self.now_s, self.log, self.idle_close_s = now_s, log, idle_close_s
        self.lock = threading.Lock()
        self.session: Recording | None = None
        self._ended: dict[str, SessionInfo] = {}
        # The recorder's own keys are recorded but are not the lab's data.
        self._own = keys.recorder_status.rsplit("/", 1)[0] + "/"
        # Tapped only while a session records (nothing flows to an idle recorder); camera
        # fields, on a key `**` does not match, only when the session asks for them.
        self._taps: list[Declared] = []
        bus.answer(keys.recorder_start, self.on_start)
        bus.answer(keys.recorder_stop, self.on_stop)
        bus.answer(keys.recorder_sessions, self.on_sessions)
        self._clients = bus.watch_liveliness(keys.recorder_client_all, self._on_client)

    # --- hooks the live recorder overrides ------------------------------------------------

    def accept(self, session: Recording, sample: Sample) -> None:
        """Take one sample of the open session: written now."""
        session.write(sample, self.log)

    def began(self, session: Recording) -> None:
        """The session opened (its samples start to come)."""

    def drain(self, session: Recording) -> None:
        """Every sample accepted before the session closed is written when this returns."""
        session.write_held(self.log)

    def token_seen(self, key: str) -> bool:
        """Whether the client's liveliness token `key` is here."""
        return self.bus.is_alive(key)

    # --- samples, and ending unasked ------------------------------------------------------

    def _on_sample(self, sample: Sample) -> None:
        session = self.session
        if session is None:
            return
        if not sample.key.startswith(self._own):
            session.last_data_s = self.now_s()
        self.accept(session, sample)

    def _on_client(self, key: str, alive: bool) -> None:
        session = self.session
        if (session is not None and session.client is not None
                and key == self.keys.recorder_client(session.client)):
            if alive:  # (back: it was this recorder's link that went, not the client)
                session.client_gone_s = None
            elif session.client_gone_s is None:
                session.client_gone_s = self.now_s()

    def link_lost(self, at_utc: str) -> None:
        """This recorder's link to the router closed at `at_utc`: the open session lost
        what was sent meanwhile (and every token seemed to go at once)."""
        session = self.session
        if session is not None and session.link_lost_at is None:
            session.link_lost_at = at_utc

    def held_up(self, held_s: float) -> None:
        """The recorder itself was held up for `held_s` (stopped, or starved of the CPU): a
        silence meanwhile is not the lab's, and is not counted as one."""
        session = self.session
        if session is not None:
            session.last_data_s = min(session.last_data_s + held_s, self.now_s())

    def check(self) -> None:
        """End the open session if it must end now (a write failed, the recorder's link
        went, it dropped samples, the lab went quiet, its client is gone), as failed with
        the reason."""
        session = self.session
        if session is None:
            return
        reason = why_close(now_s=self.now_s(), last_data_s=session.last_data_s,
                           idle_close_s=self.idle_close_s, failure=session.failure,
                           link_lost_at=session.link_lost_at, dropped=session.dropped,
                           client_gone_s=session.client_gone_s)
        if reason is not None:
            self.log.error("closing session %s: %s", session.info.name, reason)
            self.close("failed", reason, only=session)

    # --- queries (a refusal is a QueryError: the bus answers it) --------------------------

    def on_start(self, params: Mapping[str, str]) -> SessionInfo:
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
        problem = None if client is None else client_problem(client, self.keys,
                                                              self.token_seen)
        if problem is not None:
            raise QueryError(problem)
        with self.lock:
            current = self.session
            if current is not None:
                name = current.info.name
                raise QueryError(f"a session is recording: {name} (for "
                                 f"{self.now_s() - current.started_s:.0f} s); close it "
                                 f"with `fixlab sessions --close {name}`", kind="busy")
            try:
                writer, info = open_session(self.folder, self.keys,
                                            params.get("name", "session"), experiment, frames)
            except FileExistsError as exc:
                raise QueryError(str(exc)) from None
            except OSError as exc:
                raise QueryError(f"cannot create {exc.filename or self.folder}: "
                                 f"{exc.strerror or exc}") from None
            self._record_configs(writer)
            session = Recording(writer, info, SessionBook(self.keys, frames=frames),
                                self.now_s(), client)
            self.began(session)
            self.session = session
            self._taps = [self.bus.tap(self.keys.all, self._on_sample)]
            if frames:
                self._taps.append(self.bus.tap(self.keys.world_field, self._on_sample))
        self.log.info("session %s started (%s)", info.name, info.path)
        self.bus.publish(self.keys.recorder_status, info)
        return info

    def _record_configs(self, writer: SessionWriter) -> None:
        """Every service's configuration, as it answers `config/<service>`."""
        for reply in self.bus.ask_all(self.keys.config_all):
            try:
                config = json.loads(reply.payload)
                writer.add_config(str(config.get("service")), config)
            except (ValueError, AttributeError):
                self.log.warning("unreadable configuration from %s", reply.key)

    def on_stop(self, params: Mapping[str, str]) -> SessionInfo:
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
        current = self.session
        if name is not None and (current is None or current.info.name != name):
            raise QueryError(self._not_recording(name, current))
        info = self.close(outcome, params.get("reason") or "",
                          only=current if name is not None else None, timing=timing)
        if info is None:
            raise QueryError("no session is recording" if name is None
                             else self._not_recording(name, None))
        return info

    def _not_recording(self, name: str, current: Recording | None) -> str:
        """Why `name` cannot be stopped: how it ended, or that there is no such session."""
        ended = self._ended.get(name) or next(
            (s for s in list_sessions(self.folder) if s.name == name), None)
        now = f" (recording now: {current.info.name})" if current is not None else ""
        if ended is None:
            return f"no session {name}{now}"
        how = f"{ended.state} ({ended.reason})" if ended.reason else ended.state
        return f"session {name} already ended: {how}{now}"

    def on_sessions(self, params: Mapping[str, str]) -> bytes:
        only_params(params, ())
        listed = list_sessions(self.folder)
        current = self.session
        if current is not None:
            live = msgspec.structs.replace(
                current.info, duration_s=self.now_s() - current.started_s,
                **current.book.tallies())
            listed = [s for s in listed if s.name != current.info.name] + [live]
        return msgspec.json.encode(listed)

    def close(self, outcome: str, reason: str, *, only: Recording | None = None,
              timing: SessionTiming | None = None) -> SessionInfo | None:
        """End the open session (only if it is still `only`, when given), write its file
        and summary, and say so on recorder/status; None when there was none to end."""
        with self.lock:
            session = self.session
            if session is None or (only is not None and session is not only):
                return None
            self.session = None
            taps, self._taps = self._taps, []
        for tap in taps:
            tap.undeclare()
        self.drain(session)
        info = session.close(outcome, reason, self.now_s(), timing, self.log)
        self._ended[info.name] = info
        while len(self._ended) > ENDED_KEPT:
            self._ended.pop(next(iter(self._ended)))
        self.log.info("session %s %s: %d messages, %d gaps, %d sequence resets%s",
                      info.name, info.state, sum(info.message_counts.values()),
                      sum(info.gaps.values()), sum(info.seq_resets.values()),
                      f" ({info.reason})" if info.reason else "")
        try:
            self.bus.publish(self.keys.recorder_status, info)
        except Exception as exc:  # (any transport's failure) the session is closed and kept
            self.log.warning("could not publish the end of %s: %s", info.name, exc)
        return info

    def undeclare(self) -> None:
        self._clients.undeclare()
