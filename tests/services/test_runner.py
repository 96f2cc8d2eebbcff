"""The shared runner against a real Zenoh router on loopback (in this process)."""

import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from protocol.codec import encode
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import TruthSample
from services import runner
from services.bus import Inbox
from services.client import alive_services, open_client
from services.runner import ServiceContext, run_service, zenoh_config

KEYS = Keys("t1")


@pytest.fixture
def router(endpoint: str) -> Iterator[str]:
    session = zenoh.open(zenoh_config(ServiceConfig(listen=(endpoint,)), "router"))
    yield endpoint
    session.close()


def test_service_lifecycle_token_and_bad_payloads(router: str) -> None:
    config = ServiceConfig(connect=(router,), prefix=KEYS.prefix)
    stop = threading.Event()
    got: list[TruthSample] = []
    contexts: list[ServiceContext] = []
    inboxes: list[Inbox[TruthSample]] = []

    def setup(context: ServiceContext) -> None:
        contexts.append(context)
        inboxes.append(context.take(context.keys.world_truth, TruthSample, on_arrival=lambda:
                                    got.extend(r.message for r in inboxes[0].all())))

    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(
        run_service("probe", config, setup, stop=stop)))
    thread.start()
    client = open_client(router)
    try:
        deadline = time.monotonic() + 10
        while "probe" not in alive_services(client, KEYS):
            assert time.monotonic() < deadline, "the probe's liveliness token never appeared"
            time.sleep(0.05)
        key = KEYS.world_truth
        client.put(key, b"not json")
        client.put(key, b'{"stamp_s": 1}')
        good = TruthSample(stamp_s=1.0, seq=0, target_deg=1.0, pan_deg=0.5)
        client.put(key, encode(good))
        while not got:
            assert time.monotonic() < deadline, "the valid sample never arrived"
            time.sleep(0.02)
        assert got == [good]
        assert contexts[0].bad_input[key] == 2
        stop.set()
        thread.join(10)
        assert not thread.is_alive() and result == [0]
        assert "probe" not in alive_services(client, KEYS)
    finally:
        stop.set()
        client.close()


def test_unreachable_router_is_an_error_not_a_hang(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(runner, "CONNECT_TIMEOUT_MS", 300)  # not the 15 s start-up patience
    assert run_service("probe", ServiceConfig(connect=(endpoint,)), lambda context: None) == 1
