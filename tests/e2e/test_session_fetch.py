"""`fixlab sessions --fetch`: a session copied over Zenoh from the recorder that holds it,
checked by SHA-256; what the recorder refuses; a copy that does not match is not kept."""

from __future__ import annotations

import hashlib
import shutil
import time
from pathlib import Path

import pytest

from protocol.keys import Keys
from services.client import alive_services, open_client
from services.params import QueryError
from services.session_fetch import Checksums, answer_fetch, fetch_session
from services.sessions import SessionError, read_session
from tests.conftest import StartService, fixlab

FIXTURE = Path(__file__).parent.parent / "fixtures" / "session-v1.mcap"
NAME = "20261217T072717Z-fetched"


def _sessions(folder: Path) -> Path:
    folder.mkdir(parents=True)
    shutil.copy(FIXTURE, folder / f"{NAME}.mcap")
    shutil.copy(FIXTURE.with_suffix(".json"), folder / f"{NAME}.json")
    return folder


def test_the_recorder_answers_pieces_of_its_sessions_only(tmp_path: Path) -> None:
    folder = _sessions(tmp_path / "sessions")
    (tmp_path / "secret.mcap").write_bytes(b"not a session of this recorder")
    sums = Checksums()
    data, chunk = answer_fetch(folder, {"name": NAME, "offset": "100", "size": "50"}, sums,
                               recording=None)
    assert data == FIXTURE.read_bytes()[100:150]
    assert chunk.total_bytes == FIXTURE.stat().st_size
    assert chunk.sha256 == hashlib.sha256(FIXTURE.read_bytes()).hexdigest()
    for bad in ({"name": "../secret"}, {"name": "nope"}, {"name": NAME, "file": "other"},
                {"name": NAME, "size": "0"}, {"name": NAME, "path": "/etc/passwd"}):
        with pytest.raises(QueryError):
            answer_fetch(folder, bad, sums, recording=None)
    with pytest.raises(QueryError, match="still being recorded"):
        answer_fetch(folder, {"name": NAME}, sums, recording=NAME)


def test_a_copy_that_is_not_the_recorders_is_not_kept(tmp_path: Path) -> None:
    folder = _sessions(tmp_path / "sessions")
    sums = Checksums()

    def corrupting(params: str) -> tuple[bytes, bytes]:
        query = dict(p.split("=", 1) for p in params.split(";"))
        data, chunk = answer_fetch(folder, query, sums, recording=None)
        from protocol.codec import encode

        return (data[:-1] + b"\x00" if data else data), encode(chunk)

    with pytest.raises(SessionError, match="not the recorder's"):
        fetch_session(corrupting, NAME, tmp_path / "copy")
    assert list((tmp_path / "copy").iterdir()) == []  # nothing half written left


@pytest.mark.e2e
def test_a_session_is_fetched_over_zenoh_and_checked(
        start_service: StartService, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        endpoint: str) -> None:
    remote = _sessions(tmp_path / "recorder-host" / "sessions")
    monkeypatch.setenv("FIXLAB_SESSIONS_DIR", str(remote))
    start_service("router", "--listen", endpoint)
    recorder = start_service("recorder", "--connect", endpoint)
    client = open_client(endpoint, timeout_s=60)  # a loaded machine starts Python slowly
    try:
        deadline = time.monotonic() + 60
        while "recorder" not in alive_services(client, Keys()):
            assert time.monotonic() < deadline, recorder.log()
            time.sleep(0.2)
    finally:
        client.close()
    home = tmp_path / "client-home"
    monkeypatch.delenv("FIXLAB_SESSIONS_DIR")
    fetched = fixlab("sessions", "--fetch", NAME, "--connect", endpoint, home=home)
    assert fetched.returncode == 0, fetched.stderr
    copy = home / "sessions" / f"{NAME}.mcap"
    assert copy.read_bytes() == FIXTURE.read_bytes()
    assert hashlib.sha256(copy.read_bytes()).hexdigest() in fetched.stdout
    assert len(read_session(copy).messages) == 2425
    analyzed = fixlab("analyze", NAME, home=home)  # the copy is a session here like any
    assert analyzed.returncode == 0 and "camera gain" in analyzed.stdout, analyzed.stderr
    again = fixlab("sessions", "--fetch", NAME, "--connect", endpoint, home=home)
    assert again.returncode == 0, again.stderr  # the same session: nothing to copy
    missing = fixlab("sessions", "--fetch", "no-such", "--connect", endpoint, home=home)
    assert missing.returncode == 1 and "no session no-such" in missing.stderr
