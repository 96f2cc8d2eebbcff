"""A recorded run that never saw the target (a virtual run whose camera points 40 deg away,
carried out without the plan's in-view check, which refuses such a run): `fixlab analyze`
says so and exits 1, and identification leaves the run out by name. With the check, the run
is refused."""

from __future__ import annotations

from pathlib import Path

import msgspec
import pytest

from protocol.config import load_config
from services.plans import RequireInView, RunStep, run_plan
from services.session_analysis import identify_sessions
from services.target_robot.core import MotionRefused
from services.virtual import VirtualLab
from tests.conftest import fixlab

SINE = {"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0", "cycles": "3"}


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(home, a session that never saw the target, one that tracked it)."""
    home = tmp_path_factory.mktemp("home")
    folder = home / "sessions"
    # The target 40 deg off a 15 deg field of view, and a head that does not turn home.
    base = load_config(None)
    blind = VirtualLab(msgspec.structs.replace(
        base, head=msgspec.structs.replace(base.head, home_after_s=0.0)))
    blind.world.motor.pan_deg = 40.0
    blind.advance(1.0)
    unchecked = (step for step in run_plan(RunStep("never", dict(SINE), 24.5))
                 if not isinstance(step, RequireInView))
    never = blind.carry_out(unchecked, folder=folder)
    seeing = VirtualLab.started(seed=1).run(SINE, focal_mm=24.5, folder=folder, name="seen")
    assert never.session is not None and seeing.session is not None
    return home, Path(never.session.path), Path(seeing.session.path)


def test_analyze_on_a_run_that_never_saw_the_target_says_so(
        sessions: tuple[Path, Path, Path]) -> None:
    home, never, seen = sessions
    done = fixlab("analyze", never.stem, home=home)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "the target was never acquired" in done.stderr
    assert "gain" not in done.stdout  # no gain printed as if it were measured
    fine = fixlab("analyze", seen.stem, home=home)
    assert fine.returncode == 0, fine.stderr
    assert "camera gain" in fine.stdout


def test_identification_leaves_it_out_with_a_warning_naming_it(
        sessions: tuple[Path, Path, Path]) -> None:
    _, never, seen = sessions
    ident = identify_sessions([never, seen])
    warning = next(w for w in ident.warnings if never.stem in w)
    assert "never acquired" in warning
    assert [p.session for p in ident.sinusoids] == [seen.stem]



def test_a_virtual_run_begun_out_of_view_is_refused(tmp_path: Path) -> None:
    # With the head turning home, a run begun 40 deg off would find the target mid-motion
    # and measure its gain across the homing; the plan's in-view check refuses it first.
    lab = VirtualLab.started(seed=2)
    lab.world.motor.pan_deg = 40.0
    lab.advance(0.5)
    with pytest.raises(MotionRefused, match=r"not in view \(pan at \d+\.\d deg, target at"):
        lab.run(SINE, focal_mm=24.5, folder=tmp_path, name="off")
    assert not list(tmp_path.glob("*.mcap"))  # refused before anything was recorded
