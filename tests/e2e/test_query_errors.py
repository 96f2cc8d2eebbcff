"""Queries with unknown or malformed parameters against real services: every queryable
answers with an ErrorReply that names the parameter and what is allowed, echoes no more
than a short piece of the value, and logs refusals with a rate limit."""

from __future__ import annotations

import time
from pathlib import Path

import msgspec
import pytest

from protocol.keys import Keys
from services.client import alive_services, open_client, query
from tests.conftest import StartService

pytestmark = pytest.mark.e2e
KEYS = Keys()
NAMES = {"analysis", "head-controller", "target-robot", "recorder"}


def test_every_queryable_refuses_bad_parameters(start_service: StartService, endpoint: str,
                                                 tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FIXLAB_HOME", str(tmp_path / "home"))
    start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    services = {name: start_service(name, "--connect", endpoint) for name in NAMES}
    try:
        deadline = time.monotonic() + 60
        while not NAMES <= alive_services(client, KEYS):
            assert time.monotonic() < deadline, {n: s.log() for n, s in services.items()}
            time.sleep(0.1)
        cases = [
            (f"{KEYS.head_zoom}?focal_mm=30;speed=1", "speed"),
            (f"{KEYS.head_zoom}?focal_mm=1e1", "focal_mm"),
            (f"{KEYS.head_zoom}?focal_mm=0x1f", "focal_mm"),
            (f"{KEYS.target_motion}?kind=ramp;velocity_dps=inf", "velocity_dps"),
            (f"{KEYS.target_motion}?kind=ramp;velocity_dps=5;color=red", "color"),
            (f"{KEYS.target_stop}?now=1", "now"),
            (f"{KEYS.recorder_sessions}?all=1", "all"),
            (f"{KEYS.recorder_start}?name=a;colour=1", "colour"),
            (f"{KEYS.recorder_stop}?outcome=done", "outcome"),
            (f"{KEYS.recorder_stop}?why=x", "why"),
            (f"{KEYS.config('analysis')}?verbose=1", "verbose"),
            (f"{KEYS.analysis_model}?x=1", "x"),
            (f"{KEYS.analysis_load}?path=a;mode=1", "mode"),
            (f"{KEYS.analysis_bounds}?focal_mm=24.5;freq_hz=nan", "freq_hz"),
        ]
        for selector, parameter in cases:
            answers = query(client, selector, timeout_s=5.0)
            assert len(answers) == 1 and answers[0].error is not None, selector
            reply = msgspec.json.decode(answers[0].error)
            assert reply["parameter"] == parameter and reply["allowed"], (selector, reply)
        # Ten bounds queries with a 1 MB parameter: short replies, a few short log lines.
        huge = "9" * 1_000_000
        before = services["analysis"].log_path.stat().st_size
        for _ in range(10):
            answers = query(client, f"{KEYS.analysis_bounds}?focal_mm={huge};freq_hz=1",
                            timeout_s=10.0)
            assert len(answers) == 1 and answers[0].error is not None
            assert len(answers[0].error) < 2000
            assert b"(1000000 chars)" in answers[0].error
        time.sleep(0.5)
        grown = services["analysis"].log_path.stat().st_size - before
        assert grown < 5000, grown  # before: 20 MB
        assert all(s.proc.poll() is None for s in services.values())
    finally:
        client.close()
