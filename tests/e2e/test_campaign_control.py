"""A campaign as a user drives it from a terminal: Ctrl-Z pauses between runs, Ctrl-C
aborts with every session closed and marked, and the same command resumes (one run at a
time, `--jobs 1`; tests/services/test_workpool.py does Ctrl-C with runs side by side)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.recorder.store import read_session
from tests.conftest import REPO

# Whole campaigns: minutes, not the default 120 s per test.
pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(900)]
PLAN = """
[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = 1.0
cycles = 3

[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = 0.8
cycles = 40
"""


def _start(home: Path, plan: Path, out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "campaign", str(plan), "--virtual", "--jobs",
         "1", "--out", str(out)], cwd=REPO, env={**os.environ, "FIXLAB_HOME": str(home)},
        text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for(proc: subprocess.Popen[str], text: str, timeout_s: float = 120) -> list[str]:
    """Lines of stderr up to the one holding `text`."""
    assert proc.stderr is not None
    lines = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f"never saw {text!r}: {''.join(lines)}")


def test_ctrl_z_pauses_between_runs(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    proc = _start(tmp_path, plan, tmp_path / "c")
    try:
        _wait_for(proc, "[run 1 of 2")
        proc.send_signal(signal.SIGTSTP)
        _wait_for(proc, "paused after run 1 of 2")
        time.sleep(0.5)
        status = Path(f"/proc/{proc.pid}/stat").read_text().split()[2]
        assert status == "T"  # stopped, between runs
        campaign = json.loads((tmp_path / "c" / "campaign.json").read_text())
        assert [r["state"] for r in campaign["runs"]] == ["completed", "pending"]
        proc.send_signal(signal.SIGCONT)
        _wait_for(proc, "going on")
        assert proc.wait(timeout=180) == 0
    finally:
        proc.kill()
    campaign = json.loads((tmp_path / "c" / "campaign.json").read_text())
    assert [r["state"] for r in campaign["runs"]] == ["completed", "completed"]


def test_ctrl_c_marks_the_session_aborted_and_the_campaign_resumes(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    out = tmp_path / "c"
    proc = _start(tmp_path, plan, out)
    try:
        _wait_for(proc, "[run 2 of 2")
        time.sleep(2.0)  # into the second run
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
        assert proc.stderr is not None
        said = proc.stderr.read()
    finally:
        proc.kill()
    campaign = json.loads((out / "campaign.json").read_text())
    states = [(r["state"], r["reason"], r["wall_s"]) for r in campaign["runs"]]
    assert code == 130, (states, said)
    assert "run the same command again to resume" in said
    assert [r["state"] for r in campaign["runs"]] == ["completed", "aborted"], (states, said)
    sessions = sorted((out / "sessions").glob("*.mcap"))
    assert len(sessions) == 2
    aborted = read_session(sessions[1])  # a whole, readable file, marked so
    assert aborted.metadata["fixlab.outcome"]["state"] == "aborted"
    resumed = subprocess.run(
        [sys.executable, "-m", "services.cli", "campaign", str(plan), "--virtual", "--jobs",
         "1", "--out", str(out)], cwd=REPO, env={**os.environ, "FIXLAB_HOME": str(tmp_path)},
        text=True, capture_output=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "(1 to do)" in resumed.stderr
    campaign = json.loads((out / "campaign.json").read_text())
    assert [r["state"] for r in campaign["runs"]] == ["completed", "completed"]
    assert len(list((out / "sessions").glob("*.mcap"))) == 3  # the aborted one is kept
