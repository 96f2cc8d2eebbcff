"""Benchmark `fixlab validate --grid` (Table 2's focal lengths x 8 frequencies plus the ramp
line, within a probe budget): its wall time with `--jobs N` worker processes here, and
through a local Dask cluster (a `dask scheduler` and N `dask worker` processes on loopback,
one thread each), and whether both found the same boundaries. Prints figures; asserts
nothing.

    .venv/bin/python bench/bench_grid.py [--probes 116] [--jobs 2] [--port 18886]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
DASK = str(Path(sys.executable).parent / "dask")


def _validate(out: Path, probes: int, extra: list[str]) -> float:
    """One `fixlab validate --grid`; its wall time (s)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "services.cli", "validate", "--grid", "--quiet",
                    "--probes", str(probes), "--out", str(out), *extra],
                   cwd=REPO, check=True)
    return time.perf_counter() - t0


def _boundaries(out: Path) -> list[Any]:
    """What the grid found, without how it was run (jobs, cluster, timings)."""
    grid = json.loads((out / "grid.json").read_text())
    return [{k: v for k, v in found.items() if k != "execution"}
            for found in grid["validations"]]


def _cluster(port: int, workers: int, logs: Path) -> list[subprocess.Popen[bytes]]:
    address = f"tcp://127.0.0.1:{port}"
    started = [subprocess.Popen(
        [DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        stdout=(logs / "scheduler.log").open("wb"), stderr=subprocess.STDOUT,
        start_new_session=True)]
    for n in range(workers):
        started.append(subprocess.Popen(
            [DASK, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
             "--listen-address", f"tcp://127.0.0.1:{port + 2 + n}", "--name", f"w{n + 1}",
             "--memory-limit", "0", "--local-directory", str(logs / "scratch")],
            cwd=REPO, stdout=(logs / f"worker{n + 1}.log").open("wb"),
            stderr=subprocess.STDOUT, start_new_session=True))
    _await_workers(address, workers)
    return started


def _await_workers(address: str, workers: int, timeout_s: float = 60.0) -> None:
    import distributed

    dask: Any = distributed  # untyped where this uses it
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with dask.Client(address, timeout="5s") as client:
                if len(client.nthreads()) >= workers:
                    return
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"the cluster at {address} did not get {workers} workers")
        time.sleep(1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--probes", type=int, default=116,
                        help="the grid's probe budget (default 116: the least the P law's "
                             "grid takes, 2 for each of its 58 lines)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes, and workers")
    parser.add_argument("--port", type=int, default=18886, help="the Dask scheduler's port")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch)
        local_s = _validate(root / "local", args.probes, ["--jobs", str(args.jobs)])
        logs = root / "dask"
        logs.mkdir()
        started = _cluster(args.port, args.jobs, logs)
        try:
            cluster_s = _validate(root / "cluster", args.probes,
                                  ["--cluster", f"tcp://127.0.0.1:{args.port}"])
        finally:
            for proc in started:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
        same = _boundaries(root / "local") == _boundaries(root / "cluster")
        print(f"validate --grid, {args.probes} probes:")
        print(f"  --jobs {args.jobs}                 {local_s:7.1f} s")
        print(f"  --cluster ({args.jobs} Dask workers)  {cluster_s:7.1f} s")
        print(f"  same boundaries: {'yes' if same else 'NO'}")
        print((root / "local" / "summary.txt").read_text())


if __name__ == "__main__":
    main()
