"""The live and the virtual engine call the same step functions: each service's cycle is
its core's (services.*.core *Loop), and the recorder's sessions are its own behaviour
(services.recorder.recording), counted here in a short run of each."""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from protocol.codec import decode
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import SessionInfo
from services.client import alive_services, open_client, query
from services.head import HeadService
from services.head.core import HeadLoop
from services.recorder import Recorder
from services.recorder.recording import Recording, SessionRecorder
from services.runner import ServiceContext, run_service, zenoh_config
from services.target_robot import TargetRobot
from services.target_robot.core import RobotLoop
from services.virtual import VirtualLab
from services.vision import VisionServer
from services.vision.core import TargetTracker, VisionLoop
from services.world import WorldRunner
from services.world.core import RendererChoice, WorldLoop
from sim.assets import TARGET_PLATE_M
from sim.render import load_texture
from sim.world import SimWorld

STEPS: tuple[tuple[type[Any], str], ...] = (
    (WorldLoop, "publish_step"), (WorldLoop, "publish_field"), (VisionLoop, "find"),
    (VisionLoop, "publish"), (HeadLoop, "cycle"), (RobotLoop, "cycle"))
RECORDING: tuple[tuple[type[Any], str], ...] = (
    (SessionRecorder, "on_start"), (SessionRecorder, "on_stop"), (SessionRecorder, "close"),
    (Recording, "write"), (Recording, "close"))


def count_calls(monkeypatch: pytest.MonkeyPatch, steps: tuple[tuple[type[Any], str], ...]
                ) -> Counter[str]:
    """Calls into each of `steps`, by name."""
    counted: Counter[str] = Counter()
    for cls, name in steps:
        step = getattr(cls, name)

        def counting(*args: Any, _step: Callable[..., Any] = step,
                     _name: str = f"{cls.__name__}.{name}", **kwargs: Any) -> Any:
            counted[_name] += 1
            return _step(*args, **kwargs)

        monkeypatch.setattr(cls, name, counting)
    return counted


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> Counter[str]:
    """Calls into each core's step function, by name."""
    return count_calls(monkeypatch, STEPS)


def _recorded_once(recorded: Counter[str], session: SessionInfo) -> None:
    assert {name: recorded[name] for name in ("SessionRecorder.on_start",
                                              "SessionRecorder.on_stop",
                                              "SessionRecorder.close", "Recording.close")} == {
        "SessionRecorder.on_start": 1, "SessionRecorder.on_stop": 1,
        "SessionRecorder.close": 1, "Recording.close": 1}
    # Every message the session counted went through the one write.
    assert recorded["Recording.write"] == sum(session.message_counts.values()) > 0


def _every_step_called(calls: Counter[str], lab_s: float) -> None:
    assert set(calls) == {f"{cls.__name__}.{name}" for cls, name in STEPS}
    # At their rates (a live loop on a loaded machine may run late: a third is enough).
    assert calls["HeadLoop.cycle"] > 565 * lab_s / 3
    assert calls["RobotLoop.cycle"] > 250 * lab_s / 3
    assert calls["WorldLoop.publish_step"] > 565 * lab_s / 3


def test_the_virtual_engine_steps_the_cores(calls: Counter[str]) -> None:
    lab = VirtualLab(ServiceConfig())
    lab.advance(0.5)
    _every_step_called(calls, 0.5)


@pytest.fixture
def router(endpoint: str) -> Iterator[str]:
    session = zenoh.open(zenoh_config(ServiceConfig(listen=(endpoint,)), "router"))
    yield endpoint
    session.close()


def test_the_live_engine_steps_the_same_cores(calls: Counter[str], router: str) -> None:
    config = ServiceConfig(connect=(router,), prefix="one-core")
    stop = threading.Event()
    tracker = TargetTracker(load_texture(), TARGET_PLATE_M, config.optics,
                            target_distance_m=config.vision.target_distance_m,
                            score_threshold=config.vision.score_threshold,
                            search_margin_deg=config.vision.search_margin_deg)
    choice = RendererChoice(renderer="projection", reason="test", render_ms_p50=1.0,
                            render_ms_p90=1.0, budget_ms=10.0)

    def serving(make: Callable[[ServiceContext], Any]) -> Callable[[ServiceContext], None]:
        def setup(context: ServiceContext) -> None:
            service = make(context)
            context.at_stop(service.join)
            service.start()
        return setup

    services = {
        "world": serving(lambda c: WorldRunner(c, SimWorld(config.world, config.optics),
                                               choice)),
        "vision": serving(lambda c: VisionServer(c, tracker)),
        "head-controller": serving(HeadService),
        "target-robot": serving(TargetRobot),
    }
    threads = [threading.Thread(target=run_service, args=(name, config, setup),
                                kwargs={"stop": stop}) for name, setup in services.items()]
    for thread in threads:
        thread.start()
    try:
        time.sleep(3.0)
    finally:
        stop.set()
        for thread in threads:
            thread.join(15)
    _every_step_called(calls, 1.0)


def test_both_engines_record_through_the_recorders_own_behaviour(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, router: str) -> None:
    recorded = count_calls(monkeypatch, RECORDING)
    lab = VirtualLab(ServiceConfig())
    result = lab.run({"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0",
                      "cycles": "2"}, focal_mm=24.5, folder=tmp_path / "virtual", name="one")
    assert result.session is not None and result.session.state == "completed"
    _recorded_once(recorded, result.session)

    recorded.clear()
    config = ServiceConfig(connect=(router,), prefix="one-core")
    stop = threading.Event()
    thread = threading.Thread(target=run_service, args=("recorder", config, lambda c: Recorder(
        c, tmp_path / "live", idle_close_s=30.0)), kwargs={"stop": stop})
    thread.start()
    client = open_client(router, timeout_s=15)
    keys = Keys("one-core")
    try:
        deadline = time.monotonic() + 15
        while "recorder" not in alive_services(client, keys):  # (one start: a second is busy)
            assert time.monotonic() < deadline, "the recorder never came up"
        answers = query(client, f"{keys.recorder_start}?name=live;experiment="
                        + json.dumps({"kind": "test"}), timeout_s=10)
        assert answers and answers[0].ok is not None
        for seq in range(20):  # anything under the prefix is recorded
            client.put(keys.head_record, json.dumps({"stamp_s": 0.0, "seq": seq}))
        time.sleep(0.5)
        stopped = query(client, f"{keys.recorder_stop}?outcome=completed", timeout_s=10)
        assert stopped and stopped[0].ok is not None
        session = decode(stopped[0].ok, SessionInfo)
    finally:
        client.close()
        stop.set()
        thread.join(15)
    assert session.state == "completed"
    _recorded_once(recorded, session)
