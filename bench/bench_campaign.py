"""Benchmark the virtual-time runner: `fixlab campaign all --virtual` (the paper's Tables 1
and 2, 57 runs), its wall time against the lab time it simulates, and where the time goes
(physics, rendering, NCC, recording, and the rest: scheduling, messages, the controller
and the robot), then the identification and report. Prints figures; asserts nothing.

    .venv/bin/python bench/bench_campaign.py [--plan all] [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.campaign import Campaign, carry_out, virtual_executor, write_report  # noqa: E402
from services.plans import plan_named  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--plan", default="all")
    parser.add_argument("--out", type=Path, help="keep the campaign here (default: a temp dir)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        out = args.out or Path(scratch) / "campaign"
        steps = plan_named(args.plan)
        campaign = Campaign.open(out, args.plan, steps, "virtual")
        t0 = time.perf_counter()
        execute, lab = virtual_executor(0)
        built_s = time.perf_counter() - t0
        carry_out(campaign, execute, progress=True)
        runs_s = time.perf_counter() - t0
        t = lab.timings
        t1 = time.perf_counter()
        _, summary = write_report(campaign)
        report_s = time.perf_counter() - t1
        print(summary)
        print(f"\ncampaign {args.plan}: {len(steps)} runs, "
              f"{sum(r.state == 'completed' for r in campaign.runs)} completed")
        print(f"  lab time simulated   {t.lab_s:8.1f} s ({t.lab_s / 60:.1f} min)")
        print(f"  wall time, runs      {runs_s:8.1f} s  ({t.lab_s / runs_s:.2f}x real time; "
              f"building the lab {built_s:.1f} s)")
        print(f"  wall time, report    {report_s:8.1f} s  (identification and figures)")
        for name, value in (("physics (SimWorld.step)", t.physics_s),
                            ("rendering (fields)", t.render_s),
                            ("NCC (TargetTracker.find)", t.ncc_s),
                            ("recording (MCAP)", t.recording_s),
                            ("scheduling, messages, head, robot", t.scheduling_s())):
            print(f"  {name:<34} {value:7.1f} s  {100 * value / t.total_s:5.1f} %")
        print(f"  events                             {t.events:,} "
              f"({t.events / t.total_s / 1000:.0f} k/s)")


if __name__ == "__main__":
    main()
