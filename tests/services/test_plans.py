"""A run as a plan (services.plans.run_plan): the typed steps either engine carries out,
tested as data with list(plan)."""

from __future__ import annotations

from services.plans import (
    AwaitMotionEnd,
    CloseSession,
    OpenSession,
    Settle,
    SetZoom,
    StartMotion,
    ramp,
    run_of,
    run_plan,
    sinusoid,
    table1,
)


def test_a_recorded_run_zooms_settles_records_moves_follows_and_closes() -> None:
    run = sinusoid(1.0, 0.8)
    assert list(run_plan(run, frames=4)) == [
        SetZoom(24.5), Settle(0.5),
        OpenSession("sinusoid-1deg-0.8s-24.5mm",
                    {**run.params, "focal_mm": "24.5"}, frames=4),
        StartMotion({"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "0.8",
                     "cycles": "10"}),
        AwaitMotionEnd(), CloseSession()]


def test_an_unrecorded_run_opens_and_closes_no_session() -> None:
    plan = list(run_plan(ramp(10.0, 39.8), record=False, settle_s=0.0))
    assert plan == [SetZoom(39.8), Settle(0.0),
                    StartMotion({"kind": "ramp", "velocity_dps": "10.0", "arc_deg": "20.0"}),
                    AwaitMotionEnd()]


def test_a_run_is_named_once_whoever_asks_for_it() -> None:
    """`fixlab run`'s run and a campaign's table run of the same motion share a name."""
    asked = run_of({"kind": "sinusoid", "amplitude_deg": "5", "period_s": "10"}, 24.5)
    assert asked.name == next(iter(table1())).name == "sinusoid-5deg-10s-24.5mm"
    assert run_of({"kind": "ramp", "velocity_dps": "2"}, 19.9).name == "ramp-2dps-19.9mm"
