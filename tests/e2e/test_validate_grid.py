"""`fixlab validate --grid`: every focal length of Table 2, each line's probes side by side
on the worker processes, within a `--probes` budget; one figure per focal length and one
summary table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.plans import TABLE2
from services.validate import GRID_FREQS_HZ, ProbeBudgetError, probe_shares
from tests.conftest import fixlab

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(300)]


# At 2.5 Hz, without the ramp: a sinusoid line per focal length, and a motor line at the
# three short ones (where the motor's limits bind before the field of view).
GRID_LINES = 8
BUDGET = 17  # one line gets a third probe


def test_the_grid_covers_table_2s_focal_lengths_within_the_probe_budget(tmp_path: Path) -> None:
    out = tmp_path / "grid"
    done = fixlab("validate", "--grid", "--freq-hz", "2.5", "--no-ramps", "--probes",
                  str(BUDGET), "--jobs", "2", "--out", str(out), home=tmp_path, timeout_s=280)
    assert done.returncode == 0, done.stderr
    grid = json.loads((out / "grid.json").read_text())
    focals = [focal for focal, _ in TABLE2]
    assert grid["focals_mm"] == focals and grid["freqs_hz"] == [2.5]
    assert grid["execution"]["jobs"] == 2 and grid["execution"]["cluster"] == "local"
    shares = iter(probe_shares(BUDGET, GRID_LINES))
    used = 0
    for focal, validation in zip(focals, grid["validations"], strict=True):
        assert validation["focal_mm"] == focal
        line, *motors = validation["lines"]
        assert line["kind"] == "sinusoid"
        assert [m["kind"] for m in motors] == (["saturation"] if focal < 80 else [])
        for each in (line, *motors):
            assert 1 <= len(each["probes"]) <= next(shares)  # the line's share of the budget
            used += len(each["probes"])
            if each["simulated"] is None:
                assert "probe budget" in each["explanation"]
        assert (out / f"{focal:g}mm" / "validation.png").stat().st_size > 10_000
        assert json.loads((out / f"{focal:g}mm" / "validation.json").read_text()) == validation
    summary = (out / "summary.txt").read_text()
    assert summary == done.stdout.split("wrote ")[0]
    assert all(f"{focal:8g}  2.5 Hz" in summary for focal in focals)
    # Without --freq-hz the grid's lines: at least 8 frequencies across 0.25-3 Hz.
    assert len(GRID_FREQS_HZ) >= 8 and min(GRID_FREQS_HZ) == 0.25 and max(GRID_FREQS_HZ) == 3
    assert next(shares, None) is None and used <= BUDGET  # a cap on the whole grid


def test_a_probe_budget_below_two_a_line_is_refused_with_the_least_that_will_do(
        tmp_path: Path) -> None:
    done = fixlab("validate", "--grid", "--freq-hz", "2.5", "--no-ramps", "--probes", "10",
                  "--jobs", "1", "--out", str(tmp_path / "grid"), home=tmp_path)
    assert done.returncode == 2
    assert f"--probes 10 is too few for {GRID_LINES} lines" in done.stderr
    assert f"at least {2 * GRID_LINES}" in done.stderr
    assert not (tmp_path / "grid").exists()  # refused before any probe ran


def test_a_budget_is_split_exactly_over_the_lines() -> None:
    assert probe_shares(17, 8) == [3, 2, 2, 2, 2, 2, 2, 2]
    assert probe_shares(400, 6) == [67, 67, 67, 67, 66, 66]
    assert sum(probe_shares(401, 45)) == 401
    with pytest.raises(ProbeBudgetError, match="at least 16"):
        probe_shares(15, 8)
