"""Benchmark the simulated world: physics step time, field render time, and the real-time
factor the world service sustains while publishing everything. Prints figures; asserts
nothing.

    .venv/bin/python bench/bench_world.py [--service-s 30]
"""

from __future__ import annotations

import argparse
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from protocol.keys import Keys  # noqa: E402
from services.client import alive_services, open_client  # noqa: E402
from sim.render import vulkan_device_available  # noqa: E402
from sim.world import SimWorld  # noqa: E402


def percentiles_ms(seconds: list[float]) -> str:
    ms = np.array(seconds) * 1e3
    return f"median {np.median(ms):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms"


def bench_core() -> None:
    world = SimWorld()
    scene_steps, world_steps, exposures = [], [], []
    for _ in range(565):  # warm up
        world.step(render_inline=False)
    scene = world.scene
    physx_steps = []  # the ticks on which PhysX steps (one of every arm_ticks)
    for _ in range(5650):
        due = scene.physics_due
        t0 = time.perf_counter()
        scene.step()
        scene_steps.append(time.perf_counter() - t0)
        if due:
            physx_steps.append(scene_steps[-1])
    for _ in range(5650):
        t0 = time.perf_counter()
        result = world.step(render_inline=False)
        world_steps.append(time.perf_counter() - t0)
        if result.exposure is not None:
            exposures.append(result.exposure)
    lab_s = len(scene_steps) * world.dt_s
    print(f"physics, SAPIEN's PhysX step (the target arm, dt {scene.arm_ticks}/565 s, one "
          f"tick in {scene.arm_ticks}), {len(physx_steps)} steps: "
          f"{percentiles_ms(physx_steps)}; {1e3 * sum(scene_steps) / lab_s:.1f} ms per lab-second")
    print(f"world step (motor, drives, gravity compensation, physics, exposure poses), 5650 "
          f"steps: {percentiles_ms(world_steps)}")
    renders = []
    for exposure in exposures[:300]:
        t0 = time.perf_counter()
        world.render(exposure)
        renders.append(time.perf_counter() - t0)
    subs = np.mean([len(e.samples) for e in exposures])
    print(f"field render, projection renderer, {subs:.1f} sub-steps + noise, 640x480, "
          f"{len(renders)} fields: {percentiles_ms(renders)}")
    if vulkan_device_available():
        print("field render, SAPIEN renderer: a Vulkan device exists; see tests/sim")
    else:
        print("field render, SAPIEN renderer: not measured, no Vulkan device on this machine")


def bench_service(seconds: float) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    keys = Keys()
    with tempfile.TemporaryDirectory() as tmp:
        logs = {name: open(Path(tmp) / f"{name}.log", "w+") for name in ("router", "world")}  # noqa: SIM115
        cmd = [sys.executable, "-m", "services.cli", "service"]
        router = subprocess.Popen([*cmd, "router", "--listen", endpoint], cwd=REPO,
                                  stdout=logs["router"], stderr=subprocess.STDOUT)
        world = subprocess.Popen([*cmd, "world", "--connect", endpoint], cwd=REPO,
                                 stdout=logs["world"], stderr=subprocess.STDOUT)
        session = open_client(endpoint, timeout_s=15)
        counts = {"encoder": 0, "field": 0}
        lock = threading.Lock()

        def count(name: str):  # type: ignore[no-untyped-def]
            def on_sample(_sample: object) -> None:
                with lock:
                    counts[name] += 1
            return on_sample

        subscribers = [session.declare_subscriber(keys.world_encoder, count("encoder")),
                       session.declare_subscriber(keys.world_field, count("field"))]
        while "world" not in alive_services(session, keys):
            time.sleep(0.1)
        time.sleep(2.0)
        with lock:
            counts.update(encoder=0, field=0)
        t0 = time.monotonic()
        time.sleep(seconds)
        elapsed = time.monotonic() - t0
        with lock:
            rates = {k: v / elapsed for k, v in counts.items()}
        for subscriber in subscribers:
            subscriber.undeclare()
        session.close()
        world.send_signal(signal.SIGTERM)
        world.wait(10)
        router.send_signal(signal.SIGTERM)
        router.wait(10)
        logs["world"].seek(0)
        log = logs["world"].read()
        summary = re.search(r"world ran .*", log)
        print(f"world service over {seconds:g} s, a subscriber taking every encoder sample and "
              f"field: encoder {rates['encoder']:.1f} Hz (nominal 565), fields "
              f"{rates['field']:.2f} Hz (nominal 59.94)")
        print(f"world service's own account: {summary.group(0) if summary else log[-500:]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--service-s", type=float, default=30.0)
    args = parser.parse_args()
    bench_core()
    bench_service(args.service_s)


if __name__ == "__main__":
    main()
