"""The router and the analysis service as real processes, queried by a separate session."""

import json
import time
from collections.abc import Iterator

import msgspec
import pytest
import zenoh

from protocol.codec import decode
from protocol.keys import Keys
from protocol.messages import BoundsReply, ErrorReply, ModelReply, ZoomReply
from services.client import Answer, alive_services, open_client, query
from tests.conftest import ServiceProcess, StartService, fixlab_processes

pytestmark = pytest.mark.e2e
KEYS = Keys()


@pytest.fixture
def lab(start_service: StartService, endpoint: str) -> Iterator[tuple[zenoh.Session,
                                                                       list[ServiceProcess]]]:
    router = start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    analysis = start_service("analysis", "--connect", endpoint, "--clock-offset-s", "5")
    deadline = time.monotonic() + 15
    while alive_services(client, KEYS) != {"router", "analysis"}:
        assert time.monotonic() < deadline, analysis.log()
        time.sleep(0.05)
    yield client, [analysis, router]
    client.close()


def _one(answers: list[Answer]) -> Answer:
    assert len(answers) == 1, answers
    return answers[0]


def test_queries_errors_and_clean_shutdown(
    lab: tuple[zenoh.Session, list[ServiceProcess]], endpoint: str
) -> None:
    client, services = lab
    bounds = _one(query(client, KEYS.analysis_bounds + "?focal_mm=24.5;freq_hz=1"))
    assert bounds.key == KEYS.analysis_bounds  # replied on the queryable's own key
    assert bounds.ok is not None
    reply = decode(bounds.ok, BoundsReply)
    assert reply.gain == pytest.approx(1.0971, abs=1e-4)
    assert reply.phase_deg == pytest.approx(-38.93, abs=0.01)
    assert reply.max_amplitude_deg == pytest.approx(10.558, abs=1e-3)
    assert reply.stamp_s > time.monotonic()  # the service's clock runs 5 s ahead
    raw = json.loads(bounds.ok)
    assert {"fov_deg", "max_amplitude_deg", "model"} <= set(raw)

    ramp = decode(_one(query(client, KEYS.analysis_bounds + "?focal_mm=39.8;velocity_dps=10")).ok
                  or b"", BoundsReply)
    assert ramp.predicted_error_deg == pytest.approx(10 / 59.94 / 0.2)
    assert ramp.max_velocity_dps is not None and ramp.max_velocity_dps > 10

    zoom = decode(_one(query(client, KEYS.analysis_zoom + "?velocity_dps=10")).ok or b"",
                  ZoomReply)
    assert {"focal_mm", "fov_deg", "predicted_error_deg"} <= set(msgspec.to_builtins(zoom))
    assert zoom.focal_mm == 125.0
    model = decode(_one(query(client, KEYS.analysis_model)).ok or b"", ModelReply)
    assert model.model.K_A == 55.0 and model.critical_gain == pytest.approx(4 / 27)

    for selector, parameter in [
        ("?focal_mm=24.5", "freq_hz"),
        ("?focal_mm=abc;freq_hz=1", "focal_mm"),
        ("?focal_mm=-1;freq_hz=1", "focal_mm"),
        ("?focal_mm=NaN;freq_hz=1", "focal_mm"),
        ("?focal_mm=500;freq_hz=1", "focal_mm"),
        ("?focal_mm=24.5;freq_hz=0", "freq_hz"),
    ]:
        answer = _one(query(client, KEYS.analysis_bounds + selector))
        assert answer.ok is None and answer.error is not None, selector
        error = decode(answer.error, ErrorReply)
        assert error.parameter == parameter and error.allowed, selector
        assert parameter in error.error
    # Still serving after all that.
    assert _one(query(client, KEYS.analysis_bounds + "?focal_mm=24.5;freq_hz=2")).ok

    for service in services:  # analysis first, then the router
        assert service.stop() == 0, service.log()
        assert "stopped cleanly" in service.log()
    assert fixlab_processes(endpoint) == []
    analysis_log = services[0].log()
    # Six bad queries in well under a second: refusals are logged with a rate limit, the
    # first three a second (services/reporting.py Throttle), not one line each.
    assert analysis_log.count("refused") == 3
