"""Benchmark: `fixlab up` to all tokens alive, and the round trip of a bounds query.

Runs the real lab (router + analysis as local processes) on a free loopback port with a
private FIXLAB_HOME, and prints its figures; it asserts nothing.

    .venv/bin/python bench/bench_lab.py [--queries 1000] [--ups 5]
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.lab import fixlab, free_endpoint  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from services.client import open_client, query  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--queries", type=int, default=1000)
    parser.add_argument("--ups", type=int, default=5)
    args = parser.parse_args()
    endpoint = free_endpoint()
    with tempfile.TemporaryDirectory() as home:
        wall, alive = [], []
        for _ in range(args.ups):
            t0 = time.perf_counter()
            out = fixlab("up", "--router-endpoint", endpoint, home=home).stdout
            wall.append(time.perf_counter() - t0)
            match = re.search(r"alive in ([\d.]+) s", out)
            assert match, out
            alive.append(float(match.group(1)))
            fixlab("down", home=home)
        print(f"fixlab up, {args.ups} runs: command wall time median {np.median(wall):.2f} s "
              f"(max {max(wall):.2f} s); first process start to all tokens alive median "
              f"{np.median(alive):.2f} s (max {max(alive):.2f} s)")

        fixlab("up", "--router-endpoint", endpoint, home=home)
        try:
            session = open_client(endpoint)
            selector = Keys().analysis_bounds + "?focal_mm=24.5;freq_hz=1"
            for _ in range(20):  # warm up (the first query costs a few ms)
                query(session, selector)
            rtt = []
            for _ in range(args.queries):
                t0 = time.perf_counter()
                answers = query(session, selector)
                rtt.append(time.perf_counter() - t0)
                assert answers and answers[0].ok, answers
            session.close()
        finally:
            fixlab("down", home=home)
    ms = np.array(rtt) * 1e3
    print(f"bounds query round trip over Zenoh (client -> router -> analysis -> back), "
          f"{args.queries} queries: median {np.median(ms):.3f} ms, p99 "
          f"{np.percentile(ms, 99):.3f} ms, max {ms.max():.3f} ms")


if __name__ == "__main__":
    main()
