"""A run as a plan (services.plans.run_plan): the typed steps either engine carries out,
tested as data with list(plan)."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocol.messages import MOTION_KINDS
from services.plans import (
    _KEYS,
    AwaitMotionEnd,
    CloseSession,
    OpenSession,
    PlanError,
    RequireInView,
    Settle,
    SetZoom,
    StartMotion,
    estimated_lab_s,
    from_toml,
    ramp,
    run_of,
    run_plan,
    sinusoid,
    table1,
)
from services.target_robot.core import MotionRefused, parse_motion


def test_a_recorded_run_zooms_checks_the_view_settles_records_moves_follows_and_closes() -> None:
    run = sinusoid(1.0, 0.8)
    assert list(run_plan(run, frames=4)) == [
        SetZoom(24.5), RequireInView(), Settle(0.5),
        OpenSession("sinusoid-1deg-0.8s-24.5mm",
                    {**run.params, "focal_mm": "24.5"}, frames=4),
        StartMotion({"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "0.8",
                     "cycles": "10"}),
        AwaitMotionEnd(), CloseSession()]


def test_an_unrecorded_run_opens_and_closes_no_session() -> None:
    plan = list(run_plan(ramp(10.0, 39.8), record=False, settle_s=0.0))
    assert plan == [SetZoom(39.8), RequireInView(), Settle(0.0),
                    StartMotion({"kind": "ramp", "velocity_dps": "10.0", "arc_deg": "20.0"}),
                    AwaitMotionEnd()]


def test_a_run_is_named_once_whoever_asks_for_it() -> None:
    """`fixlab run`'s run and a campaign's table run of the same motion share a name."""
    asked = run_of({"kind": "sinusoid", "amplitude_deg": "5", "period_s": "10"}, 24.5)
    assert asked.name == next(iter(table1())).name == "sinusoid-5deg-10s-24.5mm"
    assert run_of({"kind": "ramp", "velocity_dps": "2"}, 19.9).name == "ramp-2dps-19.9mm"


def test_a_toml_plan_holds_motions_that_change(tmp_path: Path) -> None:
    plan = tmp_path / "changing.toml"
    plan.write_text('''
[[run]]
kind = "steps"
amplitudes_deg = [1, 3, 1.5]
period_s = 1.0
cycles = 2

[[run]]
kind = "chirp"
amplitude_deg = 1.0
f0_hz = 0.2
f1_hz = 1.0
duration_s = 8
focal_mm = 39.8

[[run]]
kind = "ramps"
velocities_dps = [[5, 15, 8], [4, 2]]

[[run]]
kind = "manoeuvre"
seed = [0, 7]
duration_s = 8
amplitude_deg = 2.0
''', encoding="utf-8")
    runs = from_toml(plan)
    assert [r.name for r in runs] == [
        "steps-1_3_1.5deg-1s-24.5mm", "chirp-1deg-0.2-1hz-8s-39.8mm",
        "ramps-5_15_8dps-24.5mm", "ramps-4_2dps-24.5mm",
        "manoeuvre-0-2deg-8s-24.5mm", "manoeuvre-7-2deg-8s-24.5mm"]
    assert runs[0].params == {"kind": "steps", "amplitudes_deg": "1.0,3.0,1.5",
                              "period_s": "1.0", "cycles": "2"}
    assert runs[5].params == {"kind": "manoeuvre", "seed": "7", "duration_s": "8",
                              "amplitude_deg": "2.0"}
    for run in runs:  # every run's parameters are what the target robot reads
        parse_motion(run.params)
    # 3 amplitudes x 2 cycles and 2 changes of 1 s; the ramps' legs at their velocities
    assert estimated_lab_s(runs[0].params) == pytest.approx(8.0 + 4.0)
    assert estimated_lab_s(runs[3].params) == pytest.approx(20 / 4 + 20 / 2 + 5.0)


@pytest.mark.parametrize("table, words", [
    ('kind = "steps"\namplitudes_deg = 1\nperiod_s = 1', "amplitudes_deg must be a list"),
    ('kind = "steps"\namplitudes_deg = [1, -2]\nperiod_s = 1', "must be positive numbers"),
    ('kind = "chirp"\namplitude_deg = 1\nf0_hz = 0.2\nduration_s = 4', "a chirp needs f1_hz"),
    ('kind = "manoeuvre"\nseed = 1.5\nduration_s = 4\namplitude_deg = 1',
     "seed must be whole numbers"),
    ('kind = "ramps"\nvelocities_dps = [5]\nperiod_s = 1', "unknown key 'period_s'"),
    ('kind = "wobble"', "kind must be one of sinusoid, ramp, steps"),
])
def test_bad_changing_runs_in_a_plan(tmp_path: Path, table: str, words: str) -> None:
    plan = tmp_path / "bad.toml"
    plan.write_text(f"[[run]]\n{table}\n", encoding="utf-8")
    with pytest.raises(PlanError, match=words):
        from_toml(plan)


def test_plans_and_the_robot_know_the_same_kinds() -> None:
    assert set(_KEYS) == set(MOTION_KINDS)
    with pytest.raises(MotionRefused) as refused:
        parse_motion({"kind": "x"})
    assert refused.value.allowed == " | ".join(MOTION_KINDS)
