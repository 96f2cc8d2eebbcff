"""Soak the live lab: a plan repeated against one lab for 30 minutes, to see whether anything
drifts. Prints figures; asserts nothing.

It brings a lab up (`fixlab up` on a free port, its own FIXLAB_HOME), runs `fixlab campaign
PLAN` live again and again into fresh folders until the time is up, and meanwhile samples
every service's memory (resident, and private: what the process alone holds, without the
shared libraries and shared-memory segments it maps) and open files every 10 s. At the end it
compares the first 5 minutes with the last 5: per service, memory and open files; per run,
the timing its session recorded (head period p99, each hop's p50/p99, fields dropped) and its
outcome (state, gaps). Every repetition's Table 1 fit (T_A, K_A) is printed too: each is a
live Table 1.

The samples and the runs' figures are written as they come (`soak/samples.csv`,
`soak/runs.csv` in the lab's home), and `soak/soak.png` draws them over time: a growth that
levels off (a heap warming up) and one that does not (a leak) look alike in two windows.

    .venv/bin/python bench/bench_soak.py [--minutes 30] [--plan table1] [--keep DIR]
"""

from __future__ import annotations

import argparse
import calendar
import csv
import json
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import psutil
from mcap.reader import make_reader

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench import lab  # noqa: E402
from bench.lab import free_endpoint  # noqa: E402
from protocol.codec import decode  # noqa: E402
from protocol.messages import SessionTiming  # noqa: E402
from services.lab import LabState  # noqa: E402
from services.sessions import TIMING_METADATA  # noqa: E402

SAMPLE_EVERY_S = 10.0
HOPS = ("world_to_vision", "vision_to_head", "head_to_world")  # as SessionTiming names them
WINDOW_S = 300.0  # the first and last 5 minutes
DRIFT_LIMIT = 0.10  # the "within 10 %"


@dataclass
class RunFigures:
    """One run of the soak, as its campaign and session recorded it."""

    ended_s: float  # since the soak began
    name: str
    state: str
    gaps: int
    head_p99_ms: float | None = None
    head_missed: int | None = None
    fields_dropped: int | None = None
    hops_ms: dict[str, tuple[float, float]] = field(default_factory=dict)  # hop: (p50, p99)


def session_figures(path: Path, name: str, state: str, t0_epoch_s: float) -> RunFigures:
    """A run's timing and gaps from its session's metadata (the summary index: no messages
    read); its time is its end, from the session's start and duration, since the soak began
    (`t0_epoch_s`, on the Unix epoch)."""
    with open(path, "rb") as stream:
        metadata = {m.name: m.metadata for m in make_reader(stream).iter_metadata()}
    started = metadata.get("fixlab.session", {}).get("started_at", "")
    duration_s = float(metadata.get("fixlab.outcome", {}).get("duration_s", "0") or 0)
    started_epoch_s = (calendar.timegm(time.strptime(started, "%Y-%m-%dT%H:%M:%SZ"))
                       if started else t0_epoch_s)
    run = RunFigures(ended_s=started_epoch_s + duration_s - t0_epoch_s, name=name,
                     state=state, gaps=0)
    gaps = json.loads(metadata.get("fixlab.outcome", {}).get("gaps", "{}") or "{}")
    run.gaps = sum(int(n) for n in gaps.values()) if isinstance(gaps, dict) else 0
    entry = metadata.get(TIMING_METADATA)
    if entry is None:
        return run
    timing = decode(entry["json"].encode(), SessionTiming)
    if timing.head_period is not None:
        run.head_p99_ms = timing.head_period.p99_ms
    run.head_missed, run.fields_dropped = timing.head_missed, timing.fields_dropped
    for hop_name, hop in timing.hops.items():
        if hop.latency is not None:
            run.hops_ms[hop_name] = (hop.latency.p50_ms, hop.latency.p99_ms)
    return run


@dataclass(frozen=True)
class MemorySample:
    t_s: float  # since the soak began
    service: str
    rss_mb: float
    private_mb: float  # USS: freed if the process went, without what it shares
    fds: int


class Sampler(threading.Thread):
    """Every SAMPLE_EVERY_S: each lab service's memory and open files, appended to `csv_path`
    as taken."""

    def __init__(self, home: Path, t0: float, csv_path: Path) -> None:
        super().__init__(daemon=True)
        self.home, self.t0, self.csv_path = home, t0, csv_path
        self.samples: list[MemorySample] = []
        self.stop = threading.Event()

    def run(self) -> None:
        with open(self.csv_path, "w", newline="") as stream:
            out = csv.writer(stream)
            out.writerow(("t_s", "service", "rss_mb", "private_mb", "fds"))
            while not self.stop.wait(SAMPLE_EVERY_S):
                state = LabState.load(self.home)
                for service in state.services if state else []:
                    proc = service.process()
                    if proc is None:
                        continue
                    try:
                        memory = proc.memory_full_info()
                        fds = proc.num_fds()
                    except psutil.Error:
                        continue
                    sample = MemorySample(time.monotonic() - self.t0, service.name,
                                          memory.rss / 1e6, memory.uss / 1e6, fds)
                    self.samples.append(sample)
                    out.writerow((f"{sample.t_s:.1f}", sample.service, f"{sample.rss_mb:.1f}",
                                  f"{sample.private_mb:.1f}", sample.fds))
                stream.flush()


def windows(times_s: Sequence[float], total_s: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(times_s, dtype=float)
    return t <= WINDOW_S, t >= total_s - WINDOW_S


def compare(label: str, first: Sequence[float], last: Sequence[float], unit: str) -> str:
    """One line: the first 5 minutes' median against the last 5 minutes', and the change."""
    if not len(first) or not len(last):
        return f"  {label:<34} (no samples in the first or last 5 minutes)"
    a, b = float(np.median(first)), float(np.median(last))
    change = (b - a) / a if a else (0.0 if b == a else float("inf"))
    verdict = "flat" if abs(change) <= DRIFT_LIMIT else "DRIFT"
    return (f"  {label:<34} first 5 min {a:9.3f} {unit:<3} last 5 min {b:9.3f} {unit:<3} "
            f"{100 * change:+6.1f} %  {verdict}")


def report(runs: list[RunFigures], samples: list[MemorySample],
           fits: list[dict[str, Any]], total_s: float) -> None:
    print(f"\nsoak: {total_s / 60:.1f} min, {len(runs)} runs, "
          f"{sum(r.state == 'completed' for r in runs)} completed, "
          f"{sum(r.gaps for r in runs)} gaps")
    for r in runs:
        if r.state != "completed":
            print(f"  NOT COMPLETED: {r.name} ({r.state})")
    for i, fit in enumerate(fits, 1):
        print(f"  repetition {i}: Table 1 fit T_A {fit['T_A_s']:.5f} s, K_A {fit['K_A']:.3f}; "
              f"sampled-data {fit['sampled_T_A_s']:.5f} s, {fit['sampled_K_A']:.3f}")
    print("per service (median of the 10-s samples):")
    for name in sorted({s.service for s in samples}):
        mine = [s for s in samples if s.service == name]
        first, last = windows([s.t_s for s in mine], total_s)
        for label, values in (("memory", [s.rss_mb for s in mine]),
                              ("private memory", [s.private_mb for s in mine])):
            array = np.array(values)
            print(compare(f"{name} {label}", array[first], array[last], "MB"))
        fds = np.array([s.fds for s in mine], dtype=float)
        print(compare(f"{name} open files", fds[first], fds[last], ""))
    print("per run (median over the runs that ended in the window):")
    first, last = windows([r.ended_s for r in runs], total_s)

    def column(get: Callable[[RunFigures], float | None], mask: np.ndarray) -> list[float]:
        return [v for r, m in zip(runs, mask, strict=True) if m and (v := get(r)) is not None]

    print(compare("head period p99", column(lambda r: r.head_p99_ms, first),
                  column(lambda r: r.head_p99_ms, last), "ms"))
    for hop in sorted({h for r in runs for h in r.hops_ms}):
        for i, stat in ((0, "p50"), (1, "p99")):
            def get(r: RunFigures, hop: str = hop, i: int = i) -> float | None:
                return r.hops_ms[hop][i] if hop in r.hops_ms else None
            print(compare(f"{hop} {stat}", column(get, first), column(get, last), "ms"))
    dropped = [r.fields_dropped or 0 for r in runs]
    missed = [r.head_missed or 0 for r in runs]
    print(f"  fields dropped in all {sum(dropped)}; head cycles missed in all {sum(missed)}")


def write_run(out: Any, run: RunFigures) -> None:
    """One row of runs.csv."""
    def cell(value: float | int | None) -> str:
        return "" if value is None else f"{value:.3f}" if isinstance(value, float) else str(value)

    hops = [cell(run.hops_ms[h][i]) if h in run.hops_ms else "" for h in HOPS for i in (0, 1)]
    out.writerow((f"{run.ended_s:.1f}", run.name, run.state, run.gaps, cell(run.head_p99_ms),
                  cell(run.head_missed), cell(run.fields_dropped), *hops))


RUNS_HEADER = ("ended_s", "name", "state", "gaps", "head_p99_ms", "head_missed",
               "fields_dropped", *(f"{h}_{s}_ms" for h in HOPS for s in ("p50", "p99")))


def plot(runs: list[RunFigures], samples: list[MemorySample], path: Path) -> None:
    """Each service's private memory, and each hop's p50/p99 per run, against the soak's time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (memory, hops) = plt.subplots(2, 1, figsize=(10, 8), sharex=True)
    for name in sorted({s.service for s in samples}):
        mine = [s for s in samples if s.service == name]
        memory.plot([s.t_s / 60 for s in mine], [s.private_mb for s in mine], label=name)
    memory.set_ylabel("private memory (MB)")
    memory.set_title("each service's private memory (USS), every 10 s")
    memory.legend(fontsize=8, ncol=2)
    for i, hop in enumerate(HOPS):
        timed = [(r.ended_s / 60, r.hops_ms[hop]) for r in runs if hop in r.hops_ms]
        if timed:
            t = [x for x, _ in timed]
            colour = f"C{i}"
            hops.plot(t, [p50 for _, (p50, _) in timed], "o-", color=colour, ms=3,
                      label=f"{hop} p50")
            hops.plot(t, [p99 for _, (_, p99) in timed], "x--", color=colour, ms=3,
                      label=f"{hop} p99")
    hops.set_yscale("log")
    hops.set_ylabel("latency per run (ms)")
    hops.set_xlabel("soak time (min)")
    hops.set_title("each run's hop latency, as its session recorded it")
    hops.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=30.0, help="how long to soak, in min")
    parser.add_argument("--plan", default="table1", help="the plan each repetition runs")
    parser.add_argument("--keep", type=Path, help="keep the lab's home (sessions, logs) here")
    args = parser.parse_args()
    home = args.keep or Path(tempfile.mkdtemp(prefix="fixlab-soak-"))
    home.mkdir(parents=True, exist_ok=True)
    endpoint = free_endpoint()

    def fixlab(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        return lab.fixlab(*argv, home=home, check=check)

    print(fixlab("up", "--router-endpoint", endpoint).stdout.strip().splitlines()[-1])
    t0, t0_epoch_s = time.monotonic(), time.time()
    soak = home / "soak"
    soak.mkdir(exist_ok=True)
    sampler = Sampler(home, t0, soak / "samples.csv")
    sampler.start()
    runs_stream = open(soak / "runs.csv", "w", newline="")  # noqa: SIM115 (kept through the loop)
    runs_csv = csv.writer(runs_stream)
    runs_csv.writerow(RUNS_HEADER)
    runs: list[RunFigures] = []
    fits: list[dict[str, Any]] = []
    try:
        repetition = 0
        while time.monotonic() - t0 < args.minutes * 60:
            repetition += 1
            out = home / "soak" / f"rep-{repetition}"
            done = fixlab("campaign", args.plan, "--out", str(out), "--connect", endpoint,
                          "--quiet", check=False)
            ended_s = time.monotonic() - t0
            campaign = json.loads((out / "campaign.json").read_text())
            for run in campaign["runs"]:
                if run.get("session"):
                    runs.append(session_figures(Path(run["session"]), run["name"],
                                                run["state"], t0_epoch_s))
                else:
                    runs.append(RunFigures(ended_s, run["name"], run["state"], 0))
                write_run(runs_csv, runs[-1])
            runs_stream.flush()
            results = out / "report" / "results.json"
            r = json.loads(results.read_text()) if results.exists() else {}
            if r.get("fit") and r.get("fit_sampled"):  # a plan without Table 1 has no fit
                fits.append({"T_A_s": r["fit"]["T_A_s"], "K_A": r["fit"]["K_A"],
                             "sampled_T_A_s": r["fit_sampled"]["T_A_s"],
                             "sampled_K_A": r["fit_sampled"]["K_A"]})
            print(f"repetition {repetition} done at {ended_s / 60:.1f} min (exit "
                  f"{done.returncode}; {len(campaign['runs'])} runs)", flush=True)
    finally:
        sampler.stop.set()
        sampler.join()
        runs_stream.close()
        fixlab("down", check=False)
    report(runs, sampler.samples, fits, time.monotonic() - t0)
    plot(runs, sampler.samples, soak / "soak.png")
    print(f"lab home (sessions, logs, campaigns): {home}; samples, runs and their figure in "
          f"{soak}")


if __name__ == "__main__":
    main()
