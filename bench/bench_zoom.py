"""Edge-of-the-envelope operation (issue 17), measured in virtual time: each motion of a plan
(default plans/zoom-auto.toml) run once at a fixed wide focal length and once with the zoom
controller on. Prints, per motion, the longest fixed focal length that would have kept the
target (from the fixed run's largest visual error: the error in degrees does not depend on
the focal length), the auto run's time-averaged and settled focal lengths, what
`analysis/zoom` recommends for a constant motion, losses, and the largest visual error as a
fraction of FOV/2 at the focal length of the moment. Draws a figure per run (focal length,
and visual error against the +-FOV/2 band) into --out. Asserts nothing.

    .venv/bin/python bench/bench_zoom.py [--plan plans/zoom-auto.toml] [--out DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from analysis.figures import zoom_run_figure  # noqa: E402
from analysis.zoom_run import ZoomSummary, ZoomTrace, summarize, zoom_trace  # noqa: E402
from protocol.config import load_config  # noqa: E402
from protocol.messages import HeadRecord, MotionPlan, ZoomControlStatus  # noqa: E402
from services.analysis_service.core import AnalysisCore  # noqa: E402
from services.plans import RunStep, plan_named, run_plan  # noqa: E402
from services.virtual import VirtualLab  # noqa: E402

WIDE_MM = 19.9  # the fixed run's focal length (Table 2's widest)


@dataclass
class Measured:
    summary: ZoomSummary
    trace: ZoomTrace
    zooms: int
    plan: MotionPlan  # as the target robot accepted it


def measure(step: RunStep, *, auto: bool, focal_mm: float) -> Measured:
    """One run of `step` in a fresh lab: auto-zoomed from focal_mm, or fixed there."""
    lab = VirtualLab.started()
    sched = lab.scheduler
    records: list[tuple[float, float, bool]] = []  # (time line, visual error, tracking)
    statuses: list[tuple[float, float]] = []  # (time line, focal length)
    record_inbox = lab._client.take(lab.keys.head_record, HeadRecord)
    status_inbox = lab._client.take(lab.keys.zoom_status, ZoomControlStatus)

    def take_records() -> None:  # (stamped on the time line as they arrive)
        records.extend((sched.now_s, r.message.visual_error_deg, r.message.tracking)
                       for r in record_inbox.all())

    def take_statuses() -> None:
        statuses.extend((sched.now_s, s.message.focal_mm) for s in status_inbox.all()
                        if s.message.active)

    sched.every(0.01, sched.now_s + 0.01, take_records)
    sched.every(0.05, sched.now_s + 0.05, take_statuses)
    run = RunStep(step.name, step.params, focal_mm, zoom_margin=step.zoom_margin if auto
                  else None)
    result = lab.carry_out(run_plan(run, record=False), folder=None)
    plan = result.plan
    # The motion's window on the time line (the robot's plan counts from when it was asked).
    window = (lab.motion_asked_s + plan.motion_start_s, lab.motion_asked_s + plan.motion_end_s)
    t, error, tracking = (np.array(c) for c in zip(*records, strict=True))
    focal_t, focal = ((np.array(c) for c in zip(*statuses, strict=True)) if auto and statuses
                      else (np.array([window[0]]), np.array([focal_mm])))
    trace = zoom_trace(t, error, tracking, focal_t, focal, window, lab.config.optics)
    summary = summarize(trace, lab.config.optics)
    if result.summary.lost and not summary.losses:
        summary = dataclasses.replace(summary, losses=1)  # (the run's own word)
    return Measured(summary, trace, lab.zoom_loop.zooms, plan)


def recommended_mm(plan: MotionPlan, margin: float) -> float | None:
    """What analysis/zoom recommends for a constant motion (None for a changing one)."""
    config = load_config(None)
    reply = AnalysisCore(config.model, config.optics).zoom_for_run(plan, margin)
    return reply.focal_mm if reply is not None else None


def figure(step: RunStep, m: Measured, out: Path) -> None:
    # (a name holds dots, "24.5mm": the stem is given its suffixes whole, not replaced)
    zoom_run_figure(m.trace, out / f"{step.name}.x", f"{step.name}: auto zoom, margin "
                    f"{step.zoom_margin:g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--plan", default=str(REPO / "plans" / "zoom-auto.toml"))
    parser.add_argument("--out", type=Path, default=Path("bench-zoom"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.perf_counter()
    for step in plan_named(args.plan):
        assert step.zoom_margin is not None, f"{step.name}: the plan must ask for zoom = auto"
        fixed = measure(step, auto=False, focal_mm=WIDE_MM)
        best_fixed = fixed.summary.fixed_best_mm
        auto = measure(step, auto=True, focal_mm=step.focal_mm)
        figure(step, auto, args.out)
        rows.append((step, best_fixed, auto, recommended_mm(auto.plan, step.zoom_margin)))
        print(f"{step.name}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("\n| motion | longest safe fixed (mm) | auto mean (mm) | auto settled (mm) | "
          "analysis/zoom (mm) | losses | largest error / (FOV/2) | zooms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    changing_fixed, changing_auto = [], []
    for step, best_fixed, auto, recommended in rows:
        rec = f"{recommended:.1f}" if recommended is not None else "-"
        a = auto.summary
        print(f"| {step.name} | {best_fixed:.1f} | {a.mean_focal_mm:.1f} | "
              f"{a.settled_focal_mm:.1f} | {rec} | {a.losses} | "
              f"{a.largest_error_fraction:.2f} | {auto.zooms} |")
        if recommended is None:
            changing_fixed.append(best_fixed)
            changing_auto.append(a.mean_focal_mm / best_fixed)
    if changing_fixed:
        fixed_all = min(changing_fixed)
        means = [r[2].summary.mean_focal_mm for r in rows if r[3] is None]
        print(f"\nchanging motions: the longest fixed focal length that keeps the target in "
              f"every one is {fixed_all:.1f} mm; auto's time-averaged focal length is "
              f"{min(means):.1f}-{max(means):.1f} mm "
              f"({min(means) / fixed_all:.2f}-{max(means) / fixed_all:.2f}x); each against "
              f"its own longest safe fixed: {min(changing_auto):.2f}-{max(changing_auto):.2f}x")
    print(f"figures in {args.out}; {time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
