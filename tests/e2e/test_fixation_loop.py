"""The whole fixation loop, in real time, over a real router: `fixlab up`, then experiments.

Tolerances, and why:
- 1 deg / 1 s sinusoid: G(s) with the world's parameters (the paper's K_V, K_C, K_A, T_A
  and T_V = 50 ms) predicts a gain of 1.097 and a lag of 38.9 deg. The simulated loop also
  samples and holds the visual error at 59.94 Hz and adds the matcher's and transport's
  delays, which the continuous G(s) ignores (issue 6 fits a model that includes them), and on
  this 2-core machine, with seven services sharing it, a few percent of fields are dropped
  and a few visual errors published late: runs give gains of 1.11-1.13 and lags of
  39-40 deg. So: gain within 0.08, phase within 4 deg.
- 10 deg/s ramp at 39.8 mm: the plant's steady-state visual error per unit velocity is
  1 / (K_C K_A) = 0.0924 s with the world's K_A = 54.1 (the visual error carries K_V, which
  cancels): the discrete model's T/K with the loop's own gain per field, K = T K_C K_A (see
  the README on the paper's 0.083 s); within 5 %.
- Parity: the same 1 deg / 1 s run in the virtual-time runner (services/virtual.py), which
  models the lab's timing but not its CPU contention: gain within 0.06, phase within 3 deg,
  largest visual error within 15 %.
"""

import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from analysis.model import closed_loop_response
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import FixationModel
from services import lab
from services.client import alive_services, open_client
from services.experiment import RunError, analyze_session, run_experiment
from services.virtual import VirtualLab
from tests.conftest import fixlab, live_run, skip_if_timing_failed

pytestmark = pytest.mark.e2e
KEYS = Keys()


@pytest.fixture
def session(running_lab: tuple[Path, str]) -> Iterator[zenoh.Session]:
    client = open_client(running_lab[1])
    yield client
    client.close()


def test_sinusoid_1deg_1s_follows_g_of_s(session: zenoh.Session) -> None:
    result = live_run(session, KEYS, {"kind": "sinusoid", "amplitude_deg": "1.0",
                                            "period_s": "1.0", "cycles": "4"},
                            focal_mm=24.5, progress=False, record=False)
    s = result.summary
    g = complex(closed_loop_response(FixationModel(), 1.0))
    assert s.target_amplitude_deg == pytest.approx(1.0, abs=0.03)
    assert s.gain == pytest.approx(abs(g), abs=0.08)
    assert s.phase_deg == pytest.approx(-38.93, abs=4.0)
    assert not s.lost and s.max_visual_error_deg < 1.0


@pytest.mark.slow  # a real-time run (the default suite keeps the 1 Hz sinusoid)
def test_ramp_10dps_at_39_8mm_has_the_steady_error_v_t_over_k(session: zenoh.Session) -> None:
    result = live_run(session, KEYS, {"kind": "ramp", "velocity_dps": "10.0",
                                            "arc_deg": "20.0"},
                            focal_mm=39.8, progress=False, record=False)
    s = result.summary
    assert len(s.steady_errors_deg) == 2
    forward, back = s.steady_errors_deg
    assert forward > 0 > back  # the camera lags behind in both directions
    plant = ServiceConfig().world
    assert s.steady_error_per_velocity_s == pytest.approx(1 / (0.2 * plant.K_A), rel=0.05)
    assert not s.lost


@pytest.mark.slow  # a real-time run (the default suite keeps the 1 Hz sinusoid)
def test_the_virtual_runner_agrees_with_the_real_time_lab(session: zenoh.Session,
                                                          tmp_path: Path) -> None:
    params = {"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0", "cycles": "4"}
    live = live_run(session, KEYS, params, focal_mm=24.5, progress=False,
                          record=False).summary
    virtual_lab = VirtualLab.started()
    run = virtual_lab.run(params, focal_mm=24.5, folder=tmp_path, name="parity")
    assert run.outcome == "completed" and run.session is not None
    virtual = analyze_session(Path(run.session.path)).summary
    assert live.gain is not None and virtual.gain is not None
    assert live.phase_deg is not None and virtual.phase_deg is not None
    assert virtual.gain == pytest.approx(live.gain, abs=0.06)
    assert virtual.phase_deg == pytest.approx(live.phase_deg, abs=3.0)
    assert virtual.max_visual_error_deg == pytest.approx(live.max_visual_error_deg, rel=0.15)
    assert not virtual.lost and not live.lost


@pytest.mark.slow  # a real-time run (the default suite keeps the 1 Hz sinusoid)
def test_a_motion_beyond_the_bound_loses_the_target(session: zenoh.Session) -> None:
    # At 100.8 mm, FOV/2 = 1.82 deg; a 3 deg sinusoid at 1 Hz gives a visual error of
    # 0.70 x 3 = 2.1 deg.
    result = live_run(session, KEYS, {"kind": "sinusoid", "amplitude_deg": "3.0",
                                            "period_s": "1.0", "cycles": "3"},
                            focal_mm=100.8, progress=False, record=False)
    assert result.summary.lost


def test_cli_run_prints_its_summary_and_refuses_what_the_arm_cannot(
        running_lab: tuple[Path, str]) -> None:
    home, _ = running_lab
    run = fixlab("run", "sinusoid", "--amplitude-deg", "1", "--period-s", "1", "--cycles", "3",
                 home=home)
    skip_if_timing_failed(run)
    assert run.returncode == 0, run.stderr
    assert "camera gain against the target" in run.stdout
    assert "target lost                      no" in run.stdout
    assert "/ 4." in run.stderr or "/ 5." in run.stderr  # the progress display
    refused = fixlab("run", "sinusoid", "--amplitude-deg", "0.5", "--period-s", "0.2", home=home)
    assert refused.returncode == 2
    assert "motion refused" in refused.stderr and "% too much" in refused.stderr
    zoom = fixlab("run", "ramp", "--velocity-dps", "10", "--focal-mm", "300", home=home)
    assert zoom.returncode == 2 and "outside the lens" in zoom.stderr


@pytest.mark.slow  # a real-time run (the default suite keeps the 1 Hz sinusoid)
def test_killing_vision_mid_run_fails_the_run_and_up_brings_it_back(
        running_lab: tuple[Path, str], session: zenoh.Session) -> None:
    home, _ = running_lab
    state = lab.LabState.load(home)
    assert state is not None
    vision = next(s for s in state.services if s.name == "vision")

    def kill_soon() -> None:
        time.sleep(2.5)
        os.kill(vision.pid, signal.SIGKILL)

    killer = threading.Thread(target=kill_soon)
    killer.start()
    with pytest.raises(RunError, match="vision stopped") as failed:
        run_experiment(session, KEYS, {"kind": "sinusoid", "amplitude_deg": "1.0",
                                       "period_s": "1.0", "cycles": "5"},
                       focal_mm=24.5, progress=False, record=False)
    killer.join()
    assert failed.value.exit_code == 1
    head_log = (home / "logs" / "head-controller.log").read_text()
    deadline = time.monotonic() + 5
    while "holding: no visual error for" not in head_log:
        assert time.monotonic() < deadline, head_log[-2000:]
        time.sleep(0.1)
        head_log = (home / "logs" / "head-controller.log").read_text()
    back = fixlab("up", home=home)
    assert back.returncode == 0, back.stdout + back.stderr
    assert "starting what is missing: vision" in back.stdout
    assert "vision" in alive_services(session, KEYS)
    # The target robot finished or braked its motion; the lab takes the next one.
    deadline = time.monotonic() + 15
    while True:
        try:
            result = live_run(session, KEYS, {"kind": "sinusoid", "amplitude_deg": "1.0",
                                                    "period_s": "1.0", "cycles": "2"},
                                    focal_mm=24.5, progress=False, record=False)
            break
        except RunError as exc:
            assert "another motion is running" in str(exc) and time.monotonic() < deadline
            time.sleep(0.5)
    assert not result.summary.lost
