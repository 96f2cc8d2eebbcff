"""Copying a session over Zenoh from the recorder that holds it (another host, a container):
the recorder answers `<prefix>/recorder/fetch?name=N;file=mcap|summary;offset=O[;size=S]`
with that piece of the file (the payload, raw bytes) and a SessionChunk (the attachment,
JSON) that says the whole file's size and SHA-256; `fetch_session` asks piece after piece,
writes them beside the destination and keeps the copy only when its SHA-256 is the
recorder's. No Zenoh here: the runners pass the query in.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path

import msgspec

from protocol.messages import SessionChunk
from services.params import QueryError, choice, only, whole
from services.sessions import SessionError, summary_path

CHUNK_BYTES = 1 << 20
MAX_CHUNK_BYTES = 8 << 20
SESSION_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,199}")
FILES = ("mcap", "summary")


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        while block := stream.read(CHUNK_BYTES):
            digest.update(block)
    return digest.hexdigest()


class Checksums:
    """SHA-256 of session files, computed once per version of a file (size and mtime)."""

    def __init__(self) -> None:
        self._known: dict[Path, tuple[int, int, str]] = {}

    def of(self, path: Path) -> str:
        stat = path.stat()
        known = self._known.get(path)
        if known is not None and known[:2] == (stat.st_size, stat.st_mtime_ns):
            return known[2]
        digest = sha256_of(path)
        self._known[path] = (stat.st_size, stat.st_mtime_ns, digest)
        return digest


def answer_fetch(folder: Path, params: Mapping[str, str], checksums: Checksums, *,
                 recording: str | None) -> tuple[bytes, SessionChunk]:
    """One piece of a session's file in `folder` (QueryError: no such session, one still
    being recorded, bad parameters). Only the sessions in `folder`, by name: never a path."""
    only(params, ("name", "file", "offset", "size"))
    name = params.get("name", "")
    if not SESSION_NAME.fullmatch(name):
        raise QueryError(f"name={name[:80]!r} is not a session name", parameter="name",
                         allowed="a session name as `recorder/sessions` lists it")
    which = choice(params, "file", FILES) if "file" in params else "mcap"
    offset = whole(params, "offset", within=(0, 1 << 62)) if "offset" in params else 0
    size = (whole(params, "size", within=(1, MAX_CHUNK_BYTES)) if "size" in params
            else CHUNK_BYTES)
    if name == recording:
        raise QueryError(f"session {name} is still being recorded: fetch it once it ends",
                         parameter="name", allowed="a session that has ended")
    mcap = folder / f"{name}.mcap"
    path = mcap if which == "mcap" else summary_path(mcap)
    if not mcap.is_file() or mcap.is_symlink() or not path.is_file() or path.is_symlink():
        raise QueryError(f"no session {name} here", parameter="name",
                         allowed="a session `recorder/sessions` lists")
    with open(path, "rb") as stream:
        stream.seek(offset)
        data = stream.read(size)
    total = path.stat().st_size
    return data, SessionChunk(name=name, file=which, offset=offset, total_bytes=total,
                              sha256=checksums.of(path))


# (params) -> (payload, attachment): one answer of the recorder; raises SessionError with
# what the recorder said when it refused.
Ask = Callable[[str], tuple[bytes, bytes]]


def fetch_file(ask: Ask, name: str, which: str, target: Path,
               progress: Callable[[int, int], None] | None = None) -> SessionChunk:
    """Copy one file of a session to `target` (via `target.part`), checked against the
    recorder's SHA-256 (SessionError when it differs or the recorder refuses)."""
    partial = target.with_name(target.name + ".part")
    digest = hashlib.sha256()
    offset = 0
    first: SessionChunk | None = None
    try:
        with open(partial, "wb") as out:
            while True:
                data, attachment = ask(f"name={name};file={which};offset={offset};"
                                       f"size={CHUNK_BYTES}")
                try:
                    chunk = msgspec.json.decode(attachment, type=SessionChunk)
                except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                    raise SessionError(f"the recorder's answer is not a session chunk: "
                                       f"{exc}") from exc
                if first is None:
                    first = chunk
                elif (chunk.sha256, chunk.total_bytes) != (first.sha256, first.total_bytes):
                    raise SessionError(f"{name}'s {which} changed while it was copied")
                if chunk.offset != offset:
                    raise SessionError(f"the recorder answered offset {chunk.offset}, not "
                                       f"{offset}")
                out.write(data)
                digest.update(data)
                offset += len(data)
                if progress is not None:
                    progress(offset, chunk.total_bytes)
                if offset >= chunk.total_bytes or not data:
                    break
        assert first is not None
        if offset != first.total_bytes or digest.hexdigest() != first.sha256:
            raise SessionError(f"the copy of {name}'s {which} is not the recorder's: "
                               f"{offset} of {first.total_bytes} bytes, SHA-256 "
                               f"{digest.hexdigest()[:16]}… against {first.sha256[:16]}…")
        os.replace(partial, target)
        return first
    finally:
        partial.unlink(missing_ok=True)


def fetch_session(ask: Ask, name: str, folder: Path,
                  progress: Callable[[int, int], None] | None = None) -> tuple[Path, str]:
    """Copy session `name` into `folder` (its MCAP file and its summary, each checked):
    the path and the MCAP file's SHA-256. A session already there with the same SHA-256 is
    not copied again; one that differs is an error (nothing is overwritten)."""
    if not SESSION_NAME.fullmatch(name):
        raise SessionError(f"{name!r} is not a session name")
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{name}.mcap"
    if target.exists():
        _, attachment = ask(f"name={name};file=mcap;offset=0;size=1")
        theirs = msgspec.json.decode(attachment, type=SessionChunk).sha256
        if sha256_of(target) == theirs:
            return target, theirs
        raise SessionError(f"{target} exists and is not the recorder's {name}: nothing "
                           "was overwritten")
    chunk = fetch_file(ask, name, "mcap", target, progress)
    try:
        fetch_file(ask, name, "summary", summary_path(target))
    except SessionError:
        target.unlink(missing_ok=True)
        raise
    return target, chunk.sha256
