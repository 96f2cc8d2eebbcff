"""A campaign against the real-time lab over Zenoh: one recorded session per run, a service
that dies mid-campaign (that run is marked failed, the campaign waits for the service to
come back and goes on), and the report listing the failed run."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from services import lab
from services.recorder.store import read_session
from tests.conftest import SLOW_MACHINE, fixlab

# Whole campaigns: minutes, not the default 120 s per test.
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(900)]
PLAN = """
[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = 1.0
cycles = 4

[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = 0.8
cycles = 6

[[run]]
kind = "sinusoid"
amplitude_deg = 0.5
period_s = 0.5
cycles = 8

[[run]]
kind = "sinusoid"
amplitude_deg = 2.5
period_s = 2.0
cycles = 3
"""


@pytest.mark.slow  # a live campaign in real time: minutes
def test_a_live_campaign_survives_a_service_dying(running_lab: tuple[Path, str],
                                                  tmp_path: Path) -> None:
    home, _ = running_lab
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    out = tmp_path / "live"
    state = lab.LabState.load(home)
    assert state is not None
    vision = next(s for s in state.services if s.name == "vision")
    brought_back: list[str] = []

    def kill_in_run_2_then_bring_back() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                runs = json.loads((out / "campaign.json").read_text())["runs"]
            except (OSError, ValueError):
                runs = []
            if runs and runs[0]["state"] == "completed":
                break
            time.sleep(0.2)
        time.sleep(4.0)  # into the second run's motion
        os.kill(vision.pid, signal.SIGKILL)
        time.sleep(2.0)
        up = fixlab("up", home=home)
        brought_back.append(up.stdout + up.stderr)

    helper = threading.Thread(target=kill_in_run_2_then_bring_back)
    helper.start()
    done = fixlab("campaign", str(plan), "--out", str(out), "--serve", home=home,
                  timeout_s=400)
    helper.join()
    runs = json.loads((out / "campaign.json").read_text())["runs"]
    slow = [r["reason"] for i, r in enumerate(runs) if i != 1 and r["state"] == "failed"
            and r["reason"].startswith("the world ")]
    if slow:
        pytest.skip(f"{SLOW_MACHINE}: {slow[0]}")
    assert done.returncode == 0, done.stdout + done.stderr
    assert brought_back and "starting what is missing: vision" in brought_back[0]
    runs = json.loads((out / "campaign.json").read_text())["runs"]
    assert [r["state"] for r in runs] == ["completed", "failed", "completed", "completed"]
    assert "vision stopped" in runs[1]["reason"]
    assert "1 runs not completed" in done.stdout and runs[1]["name"] in done.stdout
    results = json.loads((out / "report" / "results.json").read_text())
    assert results["campaign"]["failed_runs"] == [runs[1]["name"]]
    assert len(results["sinusoids"]) == 3
    fit = results["fit"]
    assert fit["converged"]
    assert fit["T_A_s"] == pytest.approx(0.025, rel=0.25) and fit["K_A"] == pytest.approx(
        55.0, rel=0.1)
    for run in (runs[0], runs[2], runs[3]):
        recorded = read_session(Path(run["session"]))
        assert recorded.metadata["fixlab.outcome"]["state"] == "completed"
    report = (out / "report" / "report.html").read_text()
    assert "failed" in report and runs[1]["name"] in report
    # --serve: the lab's analysis service now answers from the identified model.
    assert "the analysis service now answers from: identified from 3 sinusoid" in done.stdout
    bounds = fixlab("bounds", "--focal-mm", "24.5", "--freq-hz", "1", "--json", home=home)
    assert bounds.returncode == 0, bounds.stderr
    assert json.loads(bounds.stdout)["model"]["K_A"] == pytest.approx(fit["K_A"])
    assert fixlab("analyze", "--campaign", str(out), "--serve", home=home).returncode == 0
