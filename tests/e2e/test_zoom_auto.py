"""`fixlab run … --zoom auto` against a real lab over a real router: the zoom controller
zooms during a changing motion (at least twice), the target is never lost, and the session
records what it decided (zoom/status)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.sessions import read_session
from tests.conftest import fixlab, skip_if_timing_failed

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(240)]


@pytest.mark.slow  # (30 s live; the campaign test below zooms live in the default suite)
def test_auto_zoom_on_an_amplitude_step_keeps_the_target(running_lab: tuple[Path, str]
                                                          ) -> None:
    home, _ = running_lab
    run = fixlab("run", "steps", "--amplitudes-deg", "0.5,2.5", "--period-s", "1",
                 "--cycles", "4", "--zoom", "auto", "--margin", "0.7", "--quiet", home=home,
                 timeout_s=180)
    skip_if_timing_failed(run)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "target lost                      no" in run.stdout
    listed = json.loads(fixlab("sessions", "--json", home=home).stdout)
    newest = listed[-1]
    assert newest["name"].endswith("-autozoom") and newest["state"] == "completed"
    recorded = read_session(Path(newest["path"])).messages
    zooms = [m for m in recorded if m.key == "fixlab/head/events"
             and json.loads(m.payload)["kind"] == "zoom"]
    assert len(zooms) >= 2, len(zooms)
    decisions = [json.loads(m.payload) for m in recorded if m.key == "fixlab/zoom/status"]
    assert decisions and all(d["active"] for d in decisions)
    assert max(d["focal_mm"] for d in decisions) > 24.5 * 1.2  # it zoomed in


def test_a_bad_margin_is_refused_before_the_lab_is_asked(running_lab: tuple[Path, str]
                                                         ) -> None:
    home, _ = running_lab
    run = fixlab("run", "sinusoid", "--amplitude-deg", "1", "--period-s", "1", "--zoom",
                 "auto", "--margin", "1.5", home=home)
    assert run.returncode == 2 and "not in (0, 1]" in run.stderr


def test_a_live_campaign_runs_each_step_as_its_plan_says(running_lab: tuple[Path, str],
                                                         tmp_path: Path) -> None:
    """A live campaign carries out the campaign's own steps whole: a plan's `zoom = "auto"`
    reaches the lab (the live executor once dropped it, and a step's law, and ran every
    step at its fixed focal length, in sessions named as if it had not)."""
    home, _ = running_lab
    plan = tmp_path / "plan.toml"
    plan.write_text('[[run]]\nkind = "sinusoid"\namplitude_deg = 1.0\nperiod_s = 1.0\n'
                    'cycles = 4\nzoom = "auto"\n')
    run = fixlab("campaign", str(plan), "--quiet", "--out", str(tmp_path / "campaign"),
                 home=home, timeout_s=180)
    campaign = json.loads((tmp_path / "campaign" / "campaign.json").read_text())
    (step,) = campaign["runs"]
    if step["state"] == "failed" and "fields" in (step["reason"] or ""):
        pytest.skip(f"the run failed on timing: {step['reason']}")
    assert run.returncode == 0 and step["state"] == "completed", run.stdout + run.stderr
    recorded = read_session(Path(step["session"]))
    assert recorded.experiment["zoom"] == "auto"
    assert Path(step["session"]).stem.endswith("-autozoom")
    decisions = [json.loads(m.payload) for m in recorded.messages
                 if m.key == "fixlab/zoom/status"]
    assert decisions and all(d["active"] for d in decisions)
    zooms = [m for m in recorded.messages if m.key == "fixlab/head/events"
             and json.loads(m.payload)["kind"] == "zoom"]
    assert len(zooms) >= 2 and max(d["focal_mm"] for d in decisions) > 24.5 * 1.2
