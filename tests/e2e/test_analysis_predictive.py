"""The analysis service's answers for the predictive law, over a real router: the same
numbers as analysis.predictive, and the standard error reply for a bad `law`."""

import time
from collections.abc import Iterator

import pytest
import zenoh

from analysis import predictive
from protocol.codec import decode
from protocol.config import HeadConfig
from protocol.keys import Keys
from protocol.messages import BoundsReply, ErrorReply, FixationModel, Optics, ZoomReply
from services.client import alive_services, open_client, query
from tests.conftest import StartService

pytestmark = pytest.mark.e2e
KEYS = Keys()
MODEL, LAW = FixationModel(), predictive.Predictor.from_head(HeadConfig())


@pytest.fixture(scope="module")
def client(start_module_service: StartService, module_endpoint: str
           ) -> Iterator[zenoh.Session]:
    start_module_service("router", "--listen", module_endpoint)
    session = open_client(module_endpoint, timeout_s=15)
    analysis = start_module_service("analysis", "--connect", module_endpoint)
    deadline = time.monotonic() + 15
    while alive_services(session, KEYS) != {"router", "analysis"}:
        assert time.monotonic() < deadline, analysis.log()
        time.sleep(0.05)
    yield session
    session.close()


def _ok(session: zenoh.Session, selector: str) -> bytes:
    answers = query(session, selector, timeout_s=10.0)
    assert len(answers) == 1 and answers[0].ok is not None, answers
    return answers[0].ok


def test_bounds_and_zoom_for_the_predictive_law(client: zenoh.Session) -> None:
    reply = decode(_ok(client, KEYS.analysis_bounds + "?focal_mm=24.5;freq_hz=1;law=predictive"),
                   BoundsReply)
    expected = predictive.sinusoid_bound(MODEL, LAW, Optics(), focal_mm=24.5, freq_hz=1.0)
    assert reply.law == "predictive"
    assert reply.max_amplitude_deg == pytest.approx(expected.max_amplitude_deg, rel=1e-12)
    assert reply.gain == pytest.approx(expected.gain, rel=1e-12)
    assert reply.phase_deg == pytest.approx(expected.phase_deg, rel=1e-12)
    p = decode(_ok(client, KEYS.analysis_bounds + "?focal_mm=24.5;freq_hz=1"), BoundsReply)
    assert p.law == "p"
    assert p.max_amplitude_deg is not None and reply.max_amplitude_deg is not None
    assert reply.max_amplitude_deg > 2 * p.max_amplitude_deg

    ramp = decode(_ok(client, KEYS.analysis_bounds
                      + "?focal_mm=24.5;velocity_dps=10;law=predictive"), BoundsReply)
    assert ramp.law == "predictive"
    assert ramp.max_velocity_dps == pytest.approx(
        predictive.ramp_bound(MODEL, LAW, Optics(), focal_mm=24.5).max_velocity_dps, rel=1e-12)
    assert ramp.predicted_error_deg == pytest.approx(
        predictive.ramp_error_deg(MODEL, LAW, 10.0), rel=1e-12)

    zoom = decode(_ok(client, KEYS.analysis_zoom
                      + "?amplitude_deg=2;freq_hz=1;law=predictive"), ZoomReply)
    assert zoom.law == "predictive"
    assert zoom.predicted_error_deg == pytest.approx(
        predictive.sinusoid_error_deg(MODEL, LAW, 1.0, 2.0), rel=1e-12)


@pytest.mark.parametrize("key", ["bounds", "zoom"])
@pytest.mark.parametrize("law", ["pid", "", "P", "predictive;x"])
def test_a_bad_law_gets_the_error_reply(client: zenoh.Session, key: str, law: str) -> None:
    selector = (KEYS.analysis_bounds + "?focal_mm=24.5;freq_hz=1" if key == "bounds"
                else KEYS.analysis_zoom + "?amplitude_deg=1;freq_hz=1") + f";law={law}"
    answers = query(client, selector, timeout_s=10.0)
    assert len(answers) == 1 and answers[0].ok is None and answers[0].error is not None
    error = decode(answers[0].error, ErrorReply)
    if law == "predictive;x":  # `x` is a parameter of its own, and unknown
        assert error.parameter == "x"
    else:
        assert error.parameter == "law" and error.allowed == "p | predictive"
