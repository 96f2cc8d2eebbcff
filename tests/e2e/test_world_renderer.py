"""The live world's renderer and health, as a real process over a real router: it measures
what a field costs at start-up and never runs a renderer that cannot hold 59.94 Hz, says which
and why (log, config/world), and publishes WorldStatus once a second. Run both with a Vulkan
device (where there is one) and with it hidden (VK_ICD_FILENAMES at a missing file)."""

import json
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from protocol.codec import decode
from protocol.keys import Keys
from protocol.messages import WorldStatus
from services.client import alive_services, open_client
from sim.render import vulkan_device_available
from tests.conftest import ServiceProcess, StartService

pytestmark = pytest.mark.e2e
KEYS = Keys()
HIDDEN = "/nonexistent.json"
needs_device = pytest.mark.skipif(
    not vulkan_device_available(),
    reason="no Vulkan device for SAPIEN here (scripts/setup installs Mesa's lavapipe where it "
           "can: Debian 12 with bookworm-backports, Debian 13)")


def hide_device(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VK_ICD_FILENAMES", HIDDEN)


def world_up(start_service: StartService, endpoint: str, *args: str
             ) -> tuple[zenoh.Session, ServiceProcess]:
    start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    world = start_service("world", "--connect", endpoint, *args)
    # Start-up measures the renderers (SAPIEN's first render compiles shaders): be generous.
    deadline = time.monotonic() + 90
    while "world" not in alive_services(client, KEYS):
        assert time.monotonic() < deadline and world.proc.poll() is None, world.log()
        time.sleep(0.2)
    return client, world


def world_details(client: zenoh.Session) -> dict[str, object]:
    replies = [r.ok for r in client.get(KEYS.config("world"), timeout=10) if r.ok is not None]
    assert len(replies) == 1
    details: dict[str, object] = json.loads(replies[0].payload.to_string())["details"]
    return details


def renderer_line(log: str) -> str:
    lines = [line for line in log.splitlines() if " renderer: " in line]
    assert lines, log
    return lines[0]


def test_live_world_without_a_device_says_there_is_none(
        start_service: StartService, endpoint: str, monkeypatch: pytest.MonkeyPatch) -> None:
    hide_device(monkeypatch)
    client, world = world_up(start_service, endpoint)
    line = renderer_line(world.log())
    assert "renderer: projection (no Vulkan device for SAPIEN's renderer here" in line, line
    details = world_details(client)
    assert details["renderer"] == "projection"
    assert "no Vulkan device" in str(details["renderer_reason"])
    assert details["sapien_render_ms_p90"] is None
    assert 0 < float(details["render_ms_p50"]) < 1000  # type: ignore[arg-type]
    assert world.stop() == 0


@needs_device
def test_live_world_with_a_device_runs_sapien_only_if_it_holds_the_field_rate(
        start_service: StartService, endpoint: str) -> None:
    client, world = world_up(start_service, endpoint)
    details = world_details(client)
    sapien_ms, budget_ms = details["sapien_render_ms_p90"], details["render_budget_ms"]
    line = renderer_line(world.log())
    assert isinstance(budget_ms, float) and budget_ms == pytest.approx(0.6 * 1000 / 59.94,
                                                                      abs=0.01)
    if details["renderer"] == "projection":
        # The measured cost is what ruled SAPIEN out (a field over budget, or none drawn
        # in the time start-up allows it), and the log and the details say so.
        reason = str(details["renderer_reason"])
        assert "SAPIEN's renderer (minimal shader) on" in line, line
        assert "over the 10.0 ms budget" in line and reason in line, line
        if sapien_ms is None:
            assert "drew no field within 6 s of start-up" in reason, reason
        else:
            assert isinstance(sapien_ms, float) and sapien_ms > budget_ms, details
    else:  # a machine with a real GPU
        assert details["renderer"] == "sapien"
        assert isinstance(sapien_ms, float) and sapien_ms <= budget_ms, details
        assert "within the 10.0 ms budget" in line, line
    assert world.stop() == 0


@pytest.mark.parametrize("device", [
    pytest.param("visible", marks=needs_device), "hidden"])
def test_an_explicit_sapien_renderer_that_cannot_hold_the_rate_refuses_to_start(
        start_service: StartService, endpoint: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, device: str) -> None:
    if device == "hidden":
        hide_device(monkeypatch)
    config = tmp_path / "sapien.toml"
    config.write_text('[world]\nrenderer = "sapien"\n', encoding="utf-8")
    start_service("router", "--listen", endpoint)
    world = start_service("world", "--connect", endpoint, "--config", str(config))
    try:
        code = world.proc.wait(120)
    except subprocess.TimeoutExpired:
        pytest.skip("world.renderer = sapien started: SAPIEN holds the field rate here")
    log = world.log()
    assert code == 2, log
    assert "cannot build the world: world.renderer = sapien" in log, log
    if device == "hidden":
        assert "no Vulkan device" in log, log
    else:
        assert "cannot hold 59.94 Hz here" in log and "over the 10.0 ms budget" in log, log
        assert "SAPIEN's renderer (minimal shader) on" in log, log


@pytest.mark.parametrize("device", [pytest.param("visible", marks=needs_device), "hidden"])
def test_world_status_arrives_once_a_second_with_plausible_numbers(
        start_service: StartService, endpoint: str, monkeypatch: pytest.MonkeyPatch,
        device: str) -> None:
    if device == "hidden":
        hide_device(monkeypatch)
    client, world = world_up(start_service, endpoint)
    got: list[tuple[float, WorldStatus]] = []
    lock = threading.Lock()

    def on_status(sample: zenoh.Sample) -> None:
        with lock:
            got.append((time.monotonic(), decode(sample.payload.to_bytes(), WorldStatus)))

    subscriber = client.declare_subscriber(KEYS.world_status, on_status)
    deadline = time.monotonic() + 30
    while len(got) < 4:
        assert time.monotonic() < deadline, f"{len(got)} statuses in 30 s\n{world.log()}"
        time.sleep(0.1)
    subscriber.undeclare()
    with lock:
        arrivals = list(got)
    details = world_details(client)
    (t0, first), (t1, last) = arrivals[0], arrivals[-1]
    assert [s.seq for _, s in arrivals] == list(range(first.seq, first.seq + len(arrivals)))
    for _, status in arrivals:
        assert status.renderer == details["renderer"] == "projection"
        assert status.renderer_reason == details["renderer_reason"]
        assert status.window_s == pytest.approx(1.0, abs=0.3)
        assert 0.0 < status.window_real_time_factor <= 1.05
        assert 0.0 < status.real_time_factor <= 1.05
        assert status.sim_time_s == pytest.approx(status.steps / 565.0)
        assert 0.0 < status.render_ms_p50 < 200.0
        assert status.step_late_ms_p99 >= 0.0
        assert status.fields <= status.steps / 9 + 1  # one field per 9.4 physics steps
        assert status.fields_dropped <= status.fields + 5
    # The counts grow at the rates the world runs at, as seen on this test's own clock
    # (loose: the machine is shared; a world that fell behind real time is for the run to
    # fail, not this test).
    wall_s = t1 - t0
    assert (last.steps - first.steps) / 565.0 / wall_s == pytest.approx(
        sum(s.window_real_time_factor for _, s in arrivals[1:]) / (len(arrivals) - 1), abs=0.15)
    fields_hz = (last.fields + last.fields_dropped - first.fields - first.fields_dropped) / wall_s
    assert fields_hz == pytest.approx(59.94 * last.window_real_time_factor, rel=0.25)
    assert last.steps > first.steps and last.sim_time_s > first.sim_time_s
    assert world.stop() == 0
