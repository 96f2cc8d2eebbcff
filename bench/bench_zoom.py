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
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from analysis.bounds import ramp_error_deg, recommend_zoom, sinusoid_error_deg  # noqa: E402
from analysis.optics import focal_for_half_fov_mm, fov_deg  # noqa: E402
from protocol.config import load_config  # noqa: E402
from protocol.messages import HeadRecord, ZoomControlStatus  # noqa: E402
from services.plans import RunStep, plan_named, run_plan  # noqa: E402
from services.virtual import VirtualLab  # noqa: E402

WIDE_MM = 19.9  # the fixed run's focal length (Table 2's widest)
SETTLED_S = 2.0  # the settled focal length: the median over the motion's last 2 s


@dataclass
class Measured:
    lost: bool
    mean_focal_mm: float
    settled_focal_mm: float
    largest_error_fraction: float  # of FOV/2 at the focal length of the moment
    largest_error_deg: float
    zooms: int
    t_s: np.ndarray
    focal_mm: np.ndarray
    error_deg: np.ndarray


def measure(step: RunStep, *, auto: bool, focal_mm: float) -> Measured:
    """One run of `step` in a fresh lab: auto-zoomed from focal_mm, or fixed there."""
    lab = VirtualLab.started()
    sched = lab.scheduler
    records: list[tuple[float, float]] = []  # (time line, visual error)
    statuses: list[tuple[float, float]] = []  # (time line, focal length)
    record_inbox = lab._client.take(lab.keys.head_record, HeadRecord)
    status_inbox = lab._client.take(lab.keys.zoom_status, ZoomControlStatus)

    def take_records() -> None:  # (stamped on the time line as they arrive)
        records.extend((sched.now_s, r.message.visual_error_deg) for r in record_inbox.all())

    def take_statuses() -> None:
        statuses.extend((sched.now_s, s.message.focal_mm) for s in status_inbox.all())

    sched.every(0.01, sched.now_s + 0.01, take_records)
    sched.every(0.05, sched.now_s + 0.05, take_statuses)
    run = RunStep(step.name, step.params, focal_mm, zoom_margin=step.zoom_margin if auto
                  else None)
    result = lab.carry_out(run_plan(run, record=False), folder=None)
    plan = result.plan
    # The motion's window on the time line (the robot's plan counts from when it was asked).
    window = (lab.motion_asked_s + plan.motion_start_s, lab.motion_asked_s + plan.motion_end_s)
    t = np.array([r[0] for r in records])
    error = np.array([r[1] for r in records])
    inside = (t >= window[0]) & (t <= window[1])
    if statuses and auto:
        st = np.array([s[0] for s in statuses])
        sf = np.array([s[1] for s in statuses])
        focal_at = sf[np.clip(np.searchsorted(st, t, side="right") - 1, 0, len(sf) - 1)]
    else:
        focal_at = np.full_like(t, focal_mm)
    half_fov = np.array([fov_deg(f, lab.config.optics.sensor_width_mm) / 2 for f in focal_at])
    last = inside & (t >= window[1] - SETTLED_S)
    return Measured(
        lost=result.summary.lost,
        mean_focal_mm=float(np.mean(focal_at[inside])),
        settled_focal_mm=float(np.median(focal_at[last])),
        largest_error_fraction=float(np.max(np.abs(error[inside]) / half_fov[inside])),
        largest_error_deg=float(np.max(np.abs(error[inside]))),
        zooms=lab.zoom_loop.zooms,
        t_s=t[inside] - window[0], focal_mm=focal_at[inside], error_deg=error[inside])


def recommended_mm(lab_step: RunStep, margin: float) -> float | None:
    """What analysis/zoom recommends for a constant motion (None for a changing one)."""
    config = load_config(None)
    model, optics, p = config.model, config.optics, lab_step.params
    if p["kind"] == "sinusoid":
        error = sinusoid_error_deg(model, 1 / float(p["period_s"]), float(p["amplitude_deg"]))
    elif p["kind"] == "ramp":
        error = ramp_error_deg(model, float(p["velocity_dps"]))
    else:
        return None
    return recommend_zoom(optics, predicted_error_deg=error, margin=margin).focal_mm


def figure(step: RunStep, m: Measured, out: Path) -> Path:
    fig, (ax_f, ax_e) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    ax_f.plot(m.t_s, m.focal_mm, color="tab:blue")
    ax_f.set_ylabel("focal length (mm)")
    ax_f.set_title(f"{step.name}: auto zoom, margin {step.zoom_margin:g}")
    half = np.array([fov_deg(f, 6.4) / 2 for f in m.focal_mm])
    ax_e.fill_between(m.t_s, -half, half, color="tab:green", alpha=0.15, label="±FOV/2")
    ax_e.plot(m.t_s, m.error_deg, color="tab:red", lw=0.8, label="visual error")
    ax_e.set_ylabel("visual error (deg)")
    ax_e.set_xlabel("time in the motion (s)")
    ax_e.legend(loc="upper right")
    fig.tight_layout()
    path = out / f"{step.name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
        best_fixed = min(focal_for_half_fov_mm(fixed.largest_error_deg, 6.4), 125.0)
        auto = measure(step, auto=True, focal_mm=step.focal_mm)
        figure(step, auto, args.out)
        rows.append((step, best_fixed, auto, recommended_mm(step, step.zoom_margin)))
        print(f"{step.name}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("\n| motion | longest safe fixed (mm) | auto mean (mm) | auto settled (mm) | "
          "analysis/zoom (mm) | losses | largest error / (FOV/2) | zooms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    changing_fixed, changing_auto = [], []
    for step, best_fixed, auto, recommended in rows:
        rec = f"{recommended:.1f}" if recommended is not None else "-"
        print(f"| {step.name} | {best_fixed:.1f} | {auto.mean_focal_mm:.1f} | "
              f"{auto.settled_focal_mm:.1f} | {rec} | {int(auto.lost)} | "
              f"{auto.largest_error_fraction:.2f} | {auto.zooms} |")
        if recommended is None:
            changing_fixed.append(best_fixed)
            changing_auto.append(auto.mean_focal_mm)
    if changing_fixed:
        fixed_all = min(changing_fixed)
        print(f"\nchanging motions: the longest fixed focal length that keeps the target in "
              f"every one is {fixed_all:.1f} mm; auto's time-averaged focal length is "
              f"{min(changing_auto):.1f}-{max(changing_auto):.1f} mm "
              f"({min(changing_auto) / fixed_all:.2f}-{max(changing_auto) / fixed_all:.2f}x)")
    print(f"figures in {args.out}; {time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
