"""`analysis/load` over a real router: it reads only checked model files under the lab's own
folders, never blocks or grows on what it is pointed at, and its choice survives a restart."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import msgspec
import psutil
import pytest
import zenoh

from protocol.codec import decode
from protocol.keys import Keys
from protocol.messages import ErrorReply, FixationModel, ModelReply
from services.client import open_client, query
from tests.conftest import ServiceProcess, StartService

pytestmark = pytest.mark.e2e
KEYS = Keys()


def _start_analysis(start_service: StartService, client: zenoh.Session, endpoint: str
                    ) -> ServiceProcess:
    analysis = start_service("analysis", "--connect", endpoint)
    analysis.wait_alive(client, KEYS, 20)
    return analysis


def _load(client: zenoh.Session, path: object) -> tuple[ModelReply | None, ErrorReply | None]:
    answers = query(client, f"{KEYS.analysis_load}?path={path}", timeout_s=10)
    assert len(answers) == 1, answers
    if answers[0].ok is not None:
        return decode(answers[0].ok, ModelReply), None
    assert answers[0].error is not None
    return None, decode(answers[0].error, ErrorReply)


def _model(client: zenoh.Session) -> FixationModel:
    answers = query(client, KEYS.analysis_model)
    assert answers and answers[0].ok is not None
    return decode(answers[0].ok, ModelReply).model


def _write_model(path: Path, **changes: float) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    model = msgspec.structs.replace(FixationModel(), source="identified in a test", **changes)
    path.write_text(json.dumps({"model": msgspec.to_builtins(model)}))
    return path


def test_load_reads_only_checked_model_files_in_the_lab_folders(
        start_service: StartService, endpoint: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    home = tmp_path / "home"
    (home / "models").mkdir(parents=True)
    monkeypatch.setenv("FIXLAB_HOME", str(home))
    start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    try:
        analysis = _start_analysis(start_service, client, endpoint)
        fifo = home / "models" / "fifo.json"
        os.mkfifo(fifo)
        escape = home / "models" / "escape.json"
        escape.symlink_to("/etc/passwd")
        outside = _write_model(tmp_path / "elsewhere" / "model.json")
        refused: dict[str, str] = {}
        for path in ("/etc/shadow", "/root", "/root/nothing.json", "/dev/zero", fifo, escape,
                     outside, home / "models" / "missing.json", "../../etc/shadow"):
            t0 = time.monotonic()
            reply, error = _load(client, path)
            assert reply is None and error is not None, path
            assert time.monotonic() - t0 < 5.0, path  # a FIFO or /dev/zero does not block
            assert error.parameter == "path" and error.allowed
            refused[str(path)] = error.error.replace(repr(str(path)), "P")
        # One answer for all: nothing says what exists outside, or what a file holds.
        assert len(set(refused.values())) == 1, refused
        text = next(iter(refused.values()))
        assert "JSON" not in text and "malformed" not in text and "exist" not in text
        assert psutil.Process(analysis.proc.pid).memory_info().rss < 400e6  # /dev/zero
        assert _model(client) == FixationModel()

        big = home / "models" / "big.json"
        big.write_bytes(b" " * 2_000_000)
        _, error = _load(client, big)
        assert error is not None and "more than" in error.error
        bad = _write_model(home / "models" / "bad" / "model.json", K_A=-55.0, K_C=0.0)
        _, error = _load(client, bad)
        assert error is not None and "not a usable model" in error.error
        assert "K_C = 0.0 must be positive" in error.error
        unstable = _write_model(home / "models" / "unstable.json", K_A=550.0)
        _, error = _load(client, unstable)
        assert error is not None and "unstable" in error.error
        assert _model(client) == FixationModel()  # unchanged by every refusal

        good = _write_model(home / "models" / "fit" / "model.json", K_A=50.0, T_A_s=0.022)
        reply, error = _load(client, good.parent)  # its folder will do
        assert error is None and reply is not None and reply.model.K_A == 50.0
        bounds = query(client, KEYS.analysis_bounds + "?focal_mm=24.5;freq_hz=1")
        assert bounds and bounds[0].ok is not None
        # The choice survives a restart of the service.
        assert analysis.stop() == 0, analysis.log()
        restarted = _start_analysis(start_service, client, endpoint)
        assert _model(client).K_A == 50.0, restarted.log()
        assert "before the restart" in restarted.log()
        # ... checked again at start-up: a file that became unusable is not used.
        _write_model(good, K_A=-1.0)
        assert restarted.stop() == 0
        third = _start_analysis(start_service, client, endpoint)
        assert _model(client) == FixationModel()
        assert "not usable now" in third.log()
        assert query(client, f"{KEYS.analysis_load}?paper=1")[0].ok is not None
    finally:
        client.close()
