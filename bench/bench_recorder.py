"""Benchmark the recorder: sustained write throughput with every channel at 10x its
nominal rate (and, separately, with camera fields recorded at their nominal rate), the gaps
it counts at that load, the file size per minute of a standard session, and replay speed at
--speed 0. Prints figures; asserts nothing.

    .venv/bin/python bench/bench_recorder.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from protocol.codec import decode  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from protocol.messages import SessionInfo  # noqa: E402
from services.client import alive_services, open_client, query  # noqa: E402
from services.recorder.store import read_session  # noqa: E402
from services.replay import plan_replay, replay  # noqa: E402

# Nominal rates (Hz) of the lab's streams; the load runs them at 10x.
NOMINAL_HZ = {"world/encoder": 565, "world/truth": 565, "head/record": 565,
              "world/cmd/pan": 565, "vision/error": 59.94, "target/pose": 50,
              "world/cmd/arc": 250}

PUBLISHER = textwrap.dedent("""
    import sys, time, json
    sys.path.insert(0, {repo!r})
    import zenoh
    from services.client import open_client
    rates = json.loads({rates!r}); seconds = {seconds}; prefix = {prefix!r}
    fields_hz = {fields_hz}
    session = open_client({endpoint!r})
    pubs = {{k: session.declare_publisher(prefix + "/" + k,
             congestion_control=zenoh.CongestionControl.BLOCK,
             reliability=zenoh.Reliability.RELIABLE) for k in rates}}
    field = session.declare_publisher(prefix + "/world/@field",
             congestion_control=zenoh.CongestionControl.BLOCK,
             reliability=zenoh.Reliability.RELIABLE)
    pixels = []
    if fields_hz:  # real rendered fields, sensor noise and all (they compress as real ones)
        from sim.world import SimWorld
        world = SimWorld()
        while len(pixels) < 16:  # more than a 4 MB chunk holds, so none repeats within one
            world.step()
            f = world.grab_field()
            if f is not None:
                pixels.append(f.image.tobytes())
    sent = {{k: 0 for k in rates}}; sent_fields = 0
    t0 = time.monotonic()
    while (now := time.monotonic() - t0) < seconds:
        for k, hz in rates.items():
            while sent[k] < now * hz:
                pubs[k].put(b'{{"stamp_s": %f, "seq": %d, "pan_deg": 0.125, "visual_error_deg": '
                            b'-0.0625, "visual_error_age_s": 0.004, "increment_deg": 0.0}}'
                            % (now, sent[k]))
                sent[k] += 1
        while fields_hz and sent_fields < now * fields_hz:
            field.put(pixels[sent_fields % 16],
                      attachment=b'{{"stamp_s": %f, "seq": %d}}' % (now, sent_fields))
            sent_fields += 1
        time.sleep(0.002)
    print(json.dumps({{"sent": sent, "fields": sent_fields}}))
    session.close()
""")


def run_load(endpoint: str, keys: Keys, seconds: float, scale: float, fields_hz: float,
             frames: int) -> None:
    import json

    session = open_client(endpoint)
    try:
        answers = query(session, f"{keys.recorder_start}?name=load;experiment={{}};"
                        f"frames={frames}", timeout_s=5)
        assert answers and answers[0].ok, answers
        rates = {k: hz * scale for k, hz in NOMINAL_HZ.items()}
        script = PUBLISHER.format(repo=str(REPO), rates=json.dumps(rates), seconds=seconds,
                                  prefix=keys.prefix, endpoint=endpoint, fields_hz=fields_hz)
        t0 = time.monotonic()
        out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                             check=True).stdout
        elapsed = time.monotonic() - t0
        answers = query(session, keys.recorder_stop + "?outcome=completed", timeout_s=60)
        assert answers and answers[0].ok, answers
        info = decode(answers[0].ok, SessionInfo)
    finally:
        session.close()
    sent = json.loads(out)
    messages = sum(info.message_counts.values())
    size = Path(info.path).stat().st_size
    raw = sum(sent["sent"].values()) * 120 + info.message_counts.get(
        keys.world_field, 0) * 307_200
    print(f"  load {scale:g}x nominal on {len(rates)} channels"
          + (f" + camera fields at {fields_hz:g} Hz (recorded)" if fields_hz else "")
          + f", {seconds:g} s: sent {sum(sent['sent'].values()) + sent['fields']} messages, "
          f"recorded {messages} ({messages / elapsed:,.0f} msg/s, payloads "
          f"{raw / elapsed / 1e6:.1f} MB/s raw, file {size / 1e6:.1f} MB); gaps "
          f"{sum(info.gaps.values())} {info.gaps or ''}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    keys = Keys("bench")
    with tempfile.TemporaryDirectory() as folder:
        env = {**os.environ, "FIXLAB_SESSIONS_DIR": folder}
        cmd = [sys.executable, "-m", "services.cli", "service"]
        router = subprocess.Popen([*cmd, "router", "--listen", endpoint], cwd=REPO,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        recorder = subprocess.Popen([*cmd, "recorder", "--connect", endpoint, "--prefix",
                                     "bench"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
        try:
            session = open_client(endpoint, timeout_s=15)
            while "recorder" not in alive_services(session, keys):
                time.sleep(0.1)
            session.close()
            print("recorder throughput:")
            run_load(endpoint, keys, args.seconds, 10.0, 0.0, 0)
            run_load(endpoint, keys, args.seconds, 1.0, 59.94, 1)
            newest = max(Path(folder).glob("*.mcap"), key=lambda p: p.stat().st_mtime)
            session = open_client(endpoint)
            arrived = [0]
            done = threading.Event()
            total = len(read_session(newest).messages)

            def count(_sample: object) -> None:
                arrived[0] += 1
                if arrived[0] == total:
                    done.set()

            # (camera fields are on a verbatim key that `**` does not match: asked by name)
            subscribers = [session.declare_subscriber("bench-replay/**", count),
                           session.declare_subscriber(Keys("bench-replay").world_field, count)]
            time.sleep(0.5)
            t0 = time.monotonic()
            stats = replay(session, plan_replay(newest, prefix="bench-replay"), speed=0.0)
            done.wait(60)
            wall = time.monotonic() - t0
            for subscriber in subscribers:
                subscriber.undeclare()
            session.close()
            print(f"replay at --speed 0 to a subscriber: {arrived[0]} of {stats.messages} "
                  f"messages ({stats.recorded_span_s:.1f} s recorded, with camera fields) in "
                  f"{wall:.2f} s (reading the file included): "
                  f"{stats.messages / wall:,.0f} msg/s, {stats.recorded_span_s / wall:.1f}x real "
                  f"time")
        finally:
            recorder.terminate()
            recorder.wait(30)
            router.terminate()
            router.wait(10)


if __name__ == "__main__":
    main()
