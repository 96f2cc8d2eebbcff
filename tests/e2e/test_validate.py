"""`fixlab validate`: the paper's bounds tested by driving the simulated system across them
(virtual time)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import fixlab

# Whole campaigns: minutes, not the default 120 s per test.
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(900)]


# Minutes of virtual runs each (up to 300 s here): out of the default suite.
@pytest.mark.slow
def test_the_sinusoid_bound_holds_within_10_percent_at_24_5_mm(tmp_path: Path) -> None:
    out = tmp_path / "validation"
    done = fixlab("validate", "--focal-mm", "24.5", "--freq-hz", "2", "--no-ramps", "--out",
                  str(out), home=tmp_path, timeout_s=300)
    assert done.returncode == 0, done.stderr
    assert "LOST" in done.stderr and "kept" in done.stderr  # the probes, as they run
    result = json.loads((out / "validation.json").read_text())
    line, motor = result["lines"]  # the motor binds first at 2 Hz here: its line too
    assert motor["kind"] == "saturation" and motor["predicted"] < line["predicted"]
    assert motor["ratio"] == pytest.approx(1.0, abs=0.10), motor["explanation"]
    assert line["predicted"] == pytest.approx(4.449, abs=1e-3)
    # The target leaves the field where the error in the image, K_V E, reaches FOV/2; the
    # paper's bound compares E itself, and is 1/K_V - 1 = 11 % conservative (explained).
    assert line["predicted_in_image"] == pytest.approx(4.449 / 0.9, abs=1e-3)
    # Here the motor is at its acceleration limit for most of the motion well before the
    # field of view's bound: held back, the pan lags more than the linear model says, and
    # the target is lost short of K_V E = FOV/2 (within 10 % of the paper's bound, which is
    # conservative by 1/K_V - 1): the explanation says it is the motor.
    assert line["simulated"] == pytest.approx(line["predicted"], rel=0.10)
    assert line["simulated"] < 0.9 * line["predicted_in_image"]
    assert "the pan motor's limits bind" in line["explanation"], line["explanation"]
    kept = [p for p in line["probes"] if not p["lost"]]
    lost = [p for p in line["probes"] if p["lost"]]
    assert max(p["value"] for p in kept) < min(p["value"] for p in lost)
    # A run is lost when its largest visual error reaches half the field of view.
    assert max(p["max_visual_error_deg"] for p in lost) == pytest.approx(7.44, abs=0.05)
    assert (out / "validation.png").stat().st_size > 10_000
    assert "K_V E = FOV/2" in done.stdout


# Minutes of virtual runs each (up to 300 s here): out of the default suite.
@pytest.mark.slow
def test_the_ramp_bound_breaks_down_at_the_ramps_start_and_says_why(tmp_path: Path) -> None:
    out = tmp_path / "validation"
    done = fixlab("validate", "--focal-mm", "24.5", "--freq-hz", "--out", str(out),
                  home=tmp_path, timeout_s=300)
    assert done.returncode == 0, done.stderr
    (line,) = json.loads((out / "validation.json").read_text())["lines"]
    assert line["kind"] == "ramp" and line["simulated"] < 0.9 * line["predicted"]
    assert "overshoots the steady state" in line["explanation"]


def test_bad_validation_requests_are_refused(tmp_path: Path) -> None:
    lens = fixlab("validate", "--focal-mm", "500", home=tmp_path)
    assert lens.returncode == 2 and "outside the lens" in lens.stderr
    model = fixlab("validate", "--model", str(tmp_path / "none.json"), home=tmp_path)
    assert model.returncode == 2 and "cannot read the model" in model.stderr
    garbage = tmp_path / "garbage.json"
    garbage.write_text('{"model": {"K_A": "fast"}}')
    bad = fixlab("validate", "--model", str(garbage), home=tmp_path)
    assert bad.returncode == 2 and "not an identified model.json" in bad.stderr
