"""Benchmark the fixation loop: NCC time per field, the head loop's period jitter over 60 s
with every service running, and the latency from a visual error's publication by the vision
server to its first use in the head controller's record. Prints figures; asserts nothing.

The latency compares the vision clock's publication stamp with the head clock's record
stamp: this benchmark runs every service with clock offset 0 and drift 0, so both are this
machine's monotonic clock.

    .venv/bin/python bench/bench_loop.py [--seconds 60] [--no-peer-links] [--no-ncc]

`--no-peer-links` runs the lab with every link through the router, for the before/after of
the loop's direct (peer) links.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench import lab  # noqa: E402
from bench.lab import free_endpoint, head_periods  # noqa: E402
from protocol.codec import decode  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from protocol.messages import HeadRecord, Optics, VisionError  # noqa: E402
from services.client import open_client, query  # noqa: E402
from services.vision.core import TargetTracker  # noqa: E402
from sim.assets import TARGET_PLATE_M  # noqa: E402
from sim.render import load_texture  # noqa: E402
from sim.world import SimWorld  # noqa: E402


def steal_ms() -> float:
    """The time the host has taken this machine's virtual CPUs from it so far (steal, summed
    over CPUs; 0 on bare metal): a guest's scheduling cannot keep a loop on time through it."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()
    ticks = int(fields[8]) if len(fields) > 8 else 0
    return 1e3 * ticks / os.sysconf("SC_CLK_TCK")


def stats_ms(seconds: list[float] | np.ndarray) -> str:
    ms = np.asarray(seconds) * 1e3
    return f"median {np.median(ms):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms"


# Table 2's focal lengths, and Table 1's 24.5 mm.
FOCAL_LENGTHS_MM = (19.9, 24.5, 39.8, 60.6, 80.5, 100.8)


def bench_ncc() -> None:
    world = SimWorld()
    world.set_target_arc(0.0, 1.34)
    for focal in FOCAL_LENGTHS_MM:
        world.set_zoom(focal)
        fields: list[np.ndarray] = []
        while len(fields) < 200:
            world.set_pan_command(0.02 * np.sin(len(fields) / 10))  # the target drifts
            world.step()
            field = world.grab_field()
            if field is not None:
                fields.append(field.image)
        tracker = TargetTracker(load_texture(), TARGET_PLATE_M, Optics(),
                                target_distance_m=1.489, score_threshold=0.5,
                                search_margin_deg=2.0)
        whole, windowed = [], []
        for image in fields:
            tracker.last = None
            t0 = time.perf_counter()
            tracker.find(image, focal)
            whole.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            tracker.find(image, focal)
            windowed.append(time.perf_counter() - t0)
        print(f"NCC per 640x480 field at {focal:g} mm, 200 fields: whole field "
              f"{stats_ms(whole)}; windowed (+-2 deg) {stats_ms(windowed)}")


def bench_live(seconds: float, peer_links: bool) -> None:
    endpoint = free_endpoint()
    keys = Keys()
    with tempfile.TemporaryDirectory() as home:

        def fixlab(*args: str) -> str:
            return lab.fixlab(*args, home=home).stdout

        fixlab("up", "--router-endpoint", endpoint, *(() if peer_links else ("--no-peer-links",)))
        try:
            session = open_client(endpoint)
            lock = threading.Lock()
            records: list[tuple[float, float]] = []
            published: dict[float, float] = {}

            def on_record(sample: object) -> None:
                m = decode(sample.payload.to_bytes(), HeadRecord)  # type: ignore[attr-defined]
                with lock:
                    records.append((m.stamp_s, m.visual_error_deg))

            def on_error(sample: object) -> None:
                m = decode(sample.payload.to_bytes(), VisionError)  # type: ignore[attr-defined]
                with lock:
                    published.setdefault(m.visual_error_deg, m.stamp_s)

            subscribers = [session.declare_subscriber(keys.head_record, on_record),
                           session.declare_subscriber(keys.vision_error, on_error)]
            cycles = max(2, int(seconds / 5))
            answers = query(session, keys.target_motion + "?kind=sinusoid;amplitude_deg=5;"
                            f"period_s=5;cycles={cycles}", timeout_s=5)
            try:
                if not (answers and answers[0].ok):
                    raise SystemExit(f"the target robot refused the motion: {answers}")
                steal_before_ms = steal_ms()
                time.sleep(seconds)
                stolen_ms = steal_ms() - steal_before_ms
            finally:  # (an open session keeps Zenoh's callback threads, and the process, up)
                for subscriber in subscribers:
                    subscriber.undeclare()
                session.close()
        finally:
            fixlab("down")
        head_log = (Path(home) / "logs" / "head-controller.log").read_text()
        world_log = (Path(home) / "logs" / "world.log").read_text()
    print("links: " + ("vision, head and world linked directly (Zenoh peers)" if peer_links
                       else "every link through the router"))
    print(f"head loop over {seconds:g} s, all services up and a 5 deg / 5 s sinusoid running: "
          + head_periods([s for s, _ in records]))
    latencies = []
    previous = None
    for stamp, value in records:
        if value != previous and value in published:
            latencies.append(stamp - published[value])
        previous = value
    positive = [x for x in latencies if x >= 0]
    print(f"visual error publication -> first head record using it, {len(positive)} errors: "
          f"{stats_ms(positive)}")
    print(f"host steal during the run: {stolen_ms:.0f} ms of the CPUs' time (10-ms ticks)")
    print("head's own account: " + next((line.split("INFO ")[1] for line in head_log.splitlines()
                                         if "control loop period" in line), "-"))
    print("world's own account: " + next((line.split("INFO ")[1] for line in
                                          world_log.splitlines() if "world ran" in line), "-"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--no-peer-links", action="store_true",
                        help="every link through the router (fixlab up --no-peer-links)")
    parser.add_argument("--no-ncc", action="store_true", help="skip the NCC timing")
    args = parser.parse_args()
    if not args.no_ncc:
        bench_ncc()
    bench_live(args.seconds, peer_links=not args.no_peer_links)


if __name__ == "__main__":
    main()
