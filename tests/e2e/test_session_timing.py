"""A live sinusoid run's session carries the timing the run really had (fixlab.timing): the
head's control period, the world's, and the three hops of the loop, over a real router on
loopback."""

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from protocol.keys import Keys
from services.client import open_client
from services.run_result import analyze_session, report
from services.sessions import read_session
from tests.conftest import fixlab, live_run

pytestmark = pytest.mark.e2e
KEYS = Keys()


@pytest.fixture
def session(running_lab: tuple[Path, str]) -> Iterator[zenoh.Session]:
    client = open_client(running_lab[1])
    yield client
    client.close()


def test_a_sinusoid_runs_session_records_its_timing(session: zenoh.Session,
                                                    running_lab: tuple[Path, str]) -> None:
    result = live_run(session, KEYS, {"kind": "sinusoid", "amplitude_deg": "1.0",
                                      "period_s": "1.0", "cycles": "3"},
                      focal_mm=24.5, progress=False, record=True)
    assert result.session is not None and result.timing is not None
    timing = read_session(Path(result.session.path)).timing
    assert timing == result.timing  # what the run printed is what the session keeps
    assert timing.engine == "live"
    assert timing.head_period is not None and timing.head_period.count > 565
    assert timing.head_period.p50_ms == pytest.approx(1000 / 565, rel=0.05)
    assert timing.head_missed is not None and timing.head_missed >= 0
    assert timing.real_time_factor == pytest.approx(1.0, abs=0.02)
    assert timing.fields is not None and timing.fields > 100
    # The default lab's clocks all read alike: every hop is a latency, and a plausible one.
    assert set(timing.hops) == {"world_to_vision", "vision_to_head", "head_to_world"}
    for name, hop in timing.hops.items():
        assert hop.comparable, name
        assert hop.latency is not None and hop.latency.count > 100, name
        assert 0.0 < hop.latency.p50_ms < 20.0, (name, hop.latency)
        assert hop.latency.p50_ms <= hop.latency.p99_ms <= hop.latency.max_ms
    assert "  timing                           live: head period p50 " in report(result)
    # `fixlab analyze` prints the same line from the session alone.
    home = running_lab[0]
    analyzed = fixlab("analyze", result.session.name, home=home)
    assert analyzed.returncode == 0, analyzed.stderr
    line = next(x for x in report(analyze_session(Path(result.session.path))).splitlines()
                if "timing" in x)
    assert line in analyzed.stdout
