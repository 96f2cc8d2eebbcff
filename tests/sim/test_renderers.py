"""Which renderer a simulated world gets: SAPIEN's refused with the reason where no Vulkan
device exists (shown here by hiding this machine's, as FIELD-NOTES says), `fixlab doctor`
saying so, and a short virtual run on SAPIEN's camera where it exists."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.sessions import read_session
from sim.render import vulkan_device_available

REPO = Path(__file__).resolve().parents[2]
NO_DEVICE = {"VK_ICD_FILENAMES": "/nonexistent.json"}  # hides the device from one process


def run(args: list[str], env: dict[str, str], timeout_s: float = 300
        ) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, cwd=REPO, env={**os.environ, **env}, capture_output=True,
                          text=True, timeout=timeout_s)


def test_without_a_vulkan_device_sapien_is_refused_with_the_reason() -> None:
    code = ("from protocol.config import WorldConfig\n"
            "from protocol.messages import Optics\n"
            "from sim.renderers import RendererUnavailable, sim_world\n"
            "try:\n"
            "    sim_world(WorldConfig(), Optics(), 'sapien')\n"
            "except RendererUnavailable as exc:\n"
            "    print('refused:', exc)\n"
            "print('projection:', sim_world(WorldConfig(), Optics()).renderer.name)\n")
    done = run([sys.executable, "-c", code], NO_DEVICE)
    assert done.returncode == 0, done.stderr
    assert "refused: SAPIEN's renderer needs a Vulkan device and none is here" in done.stdout
    assert "projection: projection" in done.stdout


def test_doctor_says_there_is_no_device_and_what_the_lab_uses_instead(tmp_path: Path) -> None:
    done = run([sys.executable, "-m", "services.cli", "doctor", "--json", "--fields", "3"],
               {**NO_DEVICE, "XDG_CACHE_HOME": str(tmp_path)})
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["sapien"]["device"] is False
    assert "Vulkan" in report["sapien"]["detail"] or "probe" in report["sapien"]["detail"]
    assert report["live"]["renderer"] == "projection"
    assert report["live"]["renderer_reason"].startswith("no Vulkan device")
    assert report["virtual"]["sapien"].startswith("unavailable: ")
    assert report["projection"]["fields"] >= 3 and report["projection"]["median_ms"] > 0


# In the default suite (issue 16's test): 26 s here once the renderer comparisons have
# compiled SAPIEN's shaders (a first render compiles them: 20-100 s on lavapipe).
@pytest.mark.timeout(1800)
@pytest.mark.skipif(not vulkan_device_available(), reason="no Vulkan device for SAPIEN's "
                    "renderer here (scripts/setup installs Mesa >= 25's lavapipe where it can)")
def test_a_short_virtual_run_on_sapiens_camera_completes_and_tracks(tmp_path: Path) -> None:
    from services.plans import sinusoid
    from services.virtual import VirtualLab

    lab = VirtualLab.started(seed=0, renderer="sapien")
    step = sinusoid(1.0, 1.0, focal_mm=24.5, cycles=2)
    result = lab.run(step.params, focal_mm=24.5, folder=tmp_path, name=step.name)
    assert result.outcome == "completed", result.reason
    assert not result.lost
    # A 1 deg, 1 Hz sinusoid is followed with about 0.65 deg of visual error at most (the
    # same run on the projection renderer: 0.651 deg); lost or mis-tracked would be degrees.
    assert 0.3 < result.max_visual_error_deg < 1.0
    assert result.session is not None
    world = json.loads(read_session(Path(result.session.path))
                       .metadata["fixlab.config.world"]["json"])["details"]
    assert world["renderer"] == "sapien"
    assert world["renderer_settings"]["shader"] == "minimal"


def test_the_probe_cache_keeps_each_setting(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                            ) -> None:
    # The live world's probe and doctor's (live and virtual settings) do not evict each other.
    from sim.render_cost import probe_sapien_cached

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("VK_ICD_FILENAMES", NO_DEVICE["VK_ICD_FILENAMES"])
    minimal, said = probe_sapien_cached(2, now_s=1000.0, shader="minimal", timeout_s=120.0)
    assert said == "measured now" and not minimal.device
    _, said = probe_sapien_cached(2, now_s=1001.0, shader="default", timeout_s=120.0)
    assert said == "measured now"
    again, said = probe_sapien_cached(2, now_s=1060.0, shader="minimal", timeout_s=120.0)
    assert said.startswith("measured 1 min ago") and again == minimal
    _, said = probe_sapien_cached(2, now_s=1000.0 + 25 * 3600, shader="minimal",
                                  timeout_s=120.0)
    assert said == "measured now"  # a day old: measured again


def test_a_probe_that_names_no_device_in_time_is_no_device(monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    # A child slow to import SAPIEN (a loaded machine) is stopped; without a device named,
    # the world must not count it as one that could not draw a field.
    import sim.render_cost as render_cost

    monkeypatch.setattr(render_cost, "STARTUP_TIMEOUT_S", 0.5)
    lines, _, code, late_s = render_cost._run_probe(
        [sys.executable, "-c", "import time; time.sleep(30)"], None, 6.0)
    assert (lines, code) == ([], None) and late_s is not None and 0.5 <= late_s < 5
    monkeypatch.setattr(sys, "executable", "/bin/sleep")
    cost = render_cost.probe_sapien(1)  # `sleep -m ...` fails at once: a failed probe
    assert not cost.device and "the SAPIEN probe failed" in cost.detail
