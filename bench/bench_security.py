"""Benchmark: what mutual TLS and the router's access rules cost the lab.

Starts the whole lab (`fixlab up`, then `fixlab up --secure`: mutual TLS on every link, the
router's access control on) on a free loopback port with a private FIXLAB_HOME, alternating
the two `--rounds` times, and measures in each:
- the round trip of a bounds query (client -> router -> analysis -> back), as the CLI asks it
  (as admin when secure);
- the head controller's loop period, from the head's stamps on head/record as a subscriber
  receives them, and from the head's own figure in its log at shutdown.
It prints the figures; it asserts nothing.

    .venv/bin/python bench/bench_security.py [--queries 1000] [--head-s 20] [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from protocol.codec import decode  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from protocol.messages import HeadRecord  # noqa: E402
from services.client import open_client, query  # noqa: E402

KEYS = Keys()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def fixlab(*args: str, home: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, text=True,
                          capture_output=True, env={**os.environ, "FIXLAB_HOME": home},
                          check=True)


def percentiles(values_ms: list[float]) -> str:
    a = np.array(values_ms)
    return f"p50 {np.median(a):.3f} ms, p99 {np.percentile(a, 99):.3f} ms (n={len(a)})"


def measure(secure: bool, queries: int, head_s: float) -> dict[str, list[float]]:
    """One lab, up and down: bounds round trips, head periods (stamps), head's own figures."""
    port = free_port()
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as home:
        os.environ["FIXLAB_HOME"] = home  # the CLI's admin certificate is found there
        up = ["up", "--router-endpoint", endpoint, "--timeout-s", "90"]
        fixlab(*up, *(["--secure"] if secure else []), home=home)
        stamps: list[float] = []
        lock = threading.Lock()
        try:
            session = open_client(endpoint, timeout_s=15)
            time.sleep(3.0)  # the world's start-up burst settles
            selector = KEYS.analysis_bounds + "?focal_mm=24.5;freq_hz=1"
            for _ in range(20):  # warm up (the first query costs a few ms)
                query(session, selector)
            rtt = []
            for _ in range(queries):
                t0 = time.perf_counter()
                answers = query(session, selector)
                rtt.append((time.perf_counter() - t0) * 1e3)
                assert answers and answers[0].ok, answers

            def on_record(sample: zenoh.Sample) -> None:
                record = decode(sample.payload.to_bytes(), HeadRecord)
                with lock:
                    stamps.append(record.stamp_s)

            subscriber = session.declare_subscriber(KEYS.head_record, on_record)
            time.sleep(head_s)
            subscriber.undeclare()
            session.close()
        finally:
            fixlab("down", home=home)
        log = (Path(home) / "logs" / "head-controller.log").read_text(errors="replace")
    own = re.findall(r"control loop period: median ([\d.]+) ms, p99 ([\d.]+) ms", log)
    with lock:
        periods = list(np.diff(sorted(stamps)) * 1e3)
    return {"rtt_ms": rtt, "period_ms": periods,
            "own_p50_ms": [float(m[0]) for m in own[-1:]],
            "own_p99_ms": [float(m[1]) for m in own[-1:]]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--queries", type=int, default=1000)
    parser.add_argument("--head-s", type=float, default=20.0,
                        help="how long to watch head/record in each lab")
    parser.add_argument("--rounds", type=int, default=2,
                        help="plain and secure labs, alternating, this many times each")
    args = parser.parse_args()
    results: dict[bool, dict[str, list[float]]] = {
        False: {"rtt_ms": [], "period_ms": [], "own_p50_ms": [], "own_p99_ms": []},
        True: {"rtt_ms": [], "period_ms": [], "own_p50_ms": [], "own_p99_ms": []}}
    for _ in range(args.rounds):
        for secure in (False, True):
            for name, values in measure(secure, args.queries, args.head_s).items():
                results[secure][name] += values
    print(f"load average at the end: {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)")
    for secure in (False, True):
        r = results[secure]
        label = "TLS + ACL" if secure else "plain tcp"
        print(f"{label:>10}: bounds query round trip {percentiles(r['rtt_ms'])}")
        print(f"{label:>10}: head loop period from head/record stamps "
              f"{percentiles(r['period_ms'])}; the head's own log, per lab: "
              + ", ".join(f"p50 {a:.3f} / p99 {b:.3f} ms"
                          for a, b in zip(r["own_p50_ms"], r["own_p99_ms"], strict=True)))


if __name__ == "__main__":
    main()
