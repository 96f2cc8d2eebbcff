"""Where the analysis service may read a model from, how it reads it, and how its choice
survives a restart.

`analysis/load?path=P` reads only regular files of at most `[analysis] max_model_bytes`
under the lab's own folders: $FIXLAB_HOME and the configured `[analysis] models_dir`. The
path is resolved (symlinks followed) before it is checked, the file is opened without
following a last symlink and without blocking (a FIFO cannot hang the queryable), checked
again by what was opened, and read with a timeout. A path outside the folders, one that
does not exist and one that is not a regular file all get the same error, so the service
never says what exists elsewhere on its machine.
"""

from __future__ import annotations

import json
import os
import stat
import threading
from pathlib import Path

from services.analysis_service.core import QueryError

MODEL_FILE = "model.json"
READ_TIMEOUT_S = 2.0
CHOICE_FILE = "analysis-model.json"  # under $FIXLAB_HOME: the model loaded last


def model_roots(home: Path, models_dir: str) -> list[Path]:
    """The folders models may be read from, resolved."""
    roots = [Path(os.path.realpath(home))]
    if models_dir:
        roots.append(Path(os.path.realpath(Path(models_dir).expanduser())))
    return roots


def _inside(path: Path, roots: list[Path]) -> bool:
    return any(path == root or path.is_relative_to(root) for root in roots)


def read_model_file(given: str, roots: list[Path], max_bytes: int,
                    timeout_s: float = READ_TIMEOUT_S) -> tuple[Path, bytes]:
    """The resolved path and bytes of the model at `given` (a model.json, or the folder
    holding one; relative paths are from the first root); QueryError when it may not be
    read."""
    where = " or ".join(str(root) for root in roots)
    allowed = (f"a model.json (or its folder) under {where}: a regular file of at most "
               f"{max_bytes} bytes")

    def refused() -> QueryError:
        # A new one each time: one kept in a local would hold the query (through the
        # traceback) until the garbage collector ran, and the query would never end.
        return QueryError(f"path={given[:200]!r}: no model file this service may read "
                          f"there (it reads {allowed})", parameter="path", allowed=allowed)

    if not given or "\0" in given:
        raise refused()
    path = Path(os.path.realpath(roots[0] / Path(given).expanduser()))
    if not _inside(path, roots):
        raise refused()
    if path.is_dir():
        path = Path(os.path.realpath(path / MODEL_FILE))
        if not _inside(path, roots):
            raise refused()
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        raise refused() from None
    try:
        info = os.fstat(fd)
        opened = Path(os.path.realpath(f"/proc/self/fd/{fd}"))
        if not stat.S_ISREG(info.st_mode) or not _inside(opened, roots):
            raise refused()
        if info.st_size > max_bytes:
            raise QueryError(f"{path}: {info.st_size} bytes, more than a model file has (at "
                             f"most {max_bytes})", parameter="path", allowed=allowed)
        raw = _read_within(fd, max_bytes + 1, timeout_s)
    finally:
        os.close(fd)
    if raw is None:
        raise QueryError(f"{path}: reading it took more than {timeout_s:g} s",
                         parameter="path", allowed=allowed)
    if len(raw) > max_bytes:
        raise QueryError(f"{path}: more than {max_bytes} bytes", parameter="path",
                         allowed=allowed)
    return path, raw


def _read_within(fd: int, limit: int, timeout_s: float) -> bytes | None:
    """Up to `limit` bytes of fd, or None if reading takes longer than timeout_s (a file on
    a hung network mount: the reading thread is left behind, the service goes on)."""
    chunks: list[bytes] = []
    done = threading.Event()
    reader_fd = os.dup(fd)  # the caller closes fd; a thread left behind closes its own

    def read() -> None:
        try:
            size = 0
            while size < limit:
                chunk = os.read(reader_fd, min(65536, limit - size))
                if not chunk:
                    break
                chunks.append(chunk)
                size += len(chunk)
        except OSError:
            pass
        finally:
            os.close(reader_fd)
            done.set()

    threading.Thread(target=read, name="model-read", daemon=True).start()
    if not done.wait(timeout_s):
        return None
    return b"".join(chunks)


def save_choice(home: Path, path: Path | None) -> None:
    """Remember the loaded model's file (None: the configured model) for the next start."""
    choice = home / CHOICE_FILE
    if path is None:
        choice.unlink(missing_ok=True)
        return
    home.mkdir(parents=True, exist_ok=True)
    tmp = choice.with_suffix(".tmp")
    tmp.write_text(json.dumps({"path": str(path)}), encoding="utf-8")
    tmp.replace(choice)


def saved_choice(home: Path) -> str | None:
    """The model file loaded before the last restart, if any."""
    try:
        saved = json.loads((home / CHOICE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    path = saved.get("path") if isinstance(saved, dict) else None
    return path if isinstance(path, str) else None
