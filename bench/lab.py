"""What the live benchmarks share: a free loopback endpoint for their own router, `fixlab`
run against their own lab home, and the head loop's period from its record's stamps."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
HEAD_PERIOD_S = 1 / 565  # the head loop's nominal period


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def fixlab(*args: str, home: str | Path, check: bool = True) -> subprocess.CompletedProcess[str]:
    """`fixlab ARGS` with FIXLAB_HOME=home, its output captured."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, text=True,
                          capture_output=True, env={**os.environ, "FIXLAB_HOME": str(home)},
                          check=check)


def head_periods(stamps_s: list[float] | np.ndarray) -> str:
    """The head loop's period p50/p99/max and its missed cycles, from its records' stamps (a
    period of about k nominal periods counts k - 1 missed)."""
    periods = np.diff(np.asarray(stamps_s))
    missed = int(np.sum(np.maximum(np.round(periods / HEAD_PERIOD_S) - 1, 0)))
    return (f"{len(stamps_s)} records; period p50 {np.median(periods) * 1e3:.3f} ms, p99 "
            f"{np.percentile(periods, 99) * 1e3:.3f} ms, max {periods.max() * 1e3:.2f} ms; "
            f"{missed} cycles missed ({100 * missed / (len(stamps_s) + missed):.2f} %)")
