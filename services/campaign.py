"""`fixlab campaign`: carry out a plan (services.plans), one recorded session per run, in
real time against the running lab or in virtual time (services.virtual), then identify
the system from the sessions and write the report.

The campaign's folder holds `sessions/` (one MCAP per run), `campaign.json` (the plan and
each run's outcome, rewritten after every run, so an interrupted campaign resumes where it
stopped) and `report/` (results.json, the figures, report.html).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.config import ServiceConfig
from services.home import fixlab_home
from services.plans import RunStep, estimated_lab_s, run_plan
from services.run_result import RunError, RunResult
from services.sessions import openable_path, sessions_dir


def local_sessions() -> Path:
    """This machine's sessions folder (where a bind mount or `sessions --fetch` puts them)."""
    return sessions_dir(fixlab_home())


CAMPAIGN_FILE = "campaign.json"


@dataclass
class RunRecord:
    """One run of the plan (its RunStep) and how it ended, as campaign.json keeps it."""

    index: int
    step: RunStep
    state: str = "pending"  # "completed", "failed", "refused", "aborted"
    session: str | None = None
    reason: str = ""
    wall_s: float = 0.0

    @property
    def name(self) -> str:
        return self.step.name

    def to_json(self) -> dict[str, Any]:
        """campaign.json's record of the run: the step's fields beside the outcome."""
        step = self.step
        return {"index": self.index, "name": step.name, "params": step.params,
                "focal_mm": step.focal_mm, "law": step.law, "state": self.state,
                "session": self.session, "reason": self.reason, "wall_s": self.wall_s}

    @classmethod
    def from_json(cls, saved: dict[str, Any]) -> RunRecord:
        step = RunStep(saved["name"], saved["params"], saved["focal_mm"], saved.get("law"))
        return cls(saved["index"], step, saved["state"], saved["session"], saved["reason"],
                   saved["wall_s"])

    def end(self, ended: RunResult | RunError) -> None:
        """Keep how the run ended: the run that went to its end (completed or failed), or
        the error that stopped it (refused when the lab refused it: typed, not read from
        the message)."""
        if isinstance(ended, RunResult):
            self.state, self.reason = ended.outcome, ended.reason
            # The path this machine opens (a compose recorder's is the container's).
            self.session = (openable_path(ended.session.path, local_sessions())
                            if ended.session is not None else None)
            if self.session is None and not self.reason:
                self.reason = "not recorded"
            return
        self.state, self.reason = ("refused" if ended.refused else "failed"), str(ended)
        failed = ended.result.session if ended.result is not None else None
        self.session = (openable_path(failed.path, local_sessions())
                        if failed is not None else None)


@dataclass
class Campaign:
    """A plan's runs and how far it got, kept in `folder/campaign.json`."""

    folder: Path
    plan: str
    runs: list[RunRecord]
    runner: str
    timings: dict[str, float] = field(default_factory=dict)  # summed over every sitting

    def add_timings(self, timings: dict[str, float]) -> None:
        for name, value in timings.items():
            self.timings[name] = self.timings.get(name, 0.0) + value

    @property
    def sessions_dir(self) -> Path:
        return self.folder / "sessions"

    @property
    def report_dir(self) -> Path:
        return self.folder / "report"

    def save(self) -> None:
        path = self.folder / CAMPAIGN_FILE
        temporary = path.with_suffix(".tmp")
        temporary.write_text(json.dumps({
            "plan": self.plan, "runner": self.runner, "timings": self.timings,
            "runs": [r.to_json() for r in self.runs]}, indent=2), encoding="utf-8")
        os.replace(temporary, path)  # never a half-written campaign file

    @classmethod
    def open(cls, folder: Path, plan: str, steps: Sequence[RunStep], runner: str) -> Campaign:
        """A new campaign, or the one in `folder` if it has the same runs (to resume)."""
        folder.mkdir(parents=True, exist_ok=True)
        runs = [RunRecord(i, step) for i, step in enumerate(steps)]
        path = folder / CAMPAIGN_FILE
        if path.exists():
            saved = json.loads(path.read_text(encoding="utf-8"))
            old = [RunRecord.from_json(r) for r in saved["runs"]]
            if [r.step for r in old] != [r.step for r in runs]:
                raise ValueError(f"{folder} holds another campaign ({saved['plan']}, "
                                 f"{len(old)} runs): give another --out folder")
            runs = old
            timings = saved.get("timings", {})
        else:
            timings = {}
        campaign = cls(folder, plan, runs, runner, timings)
        campaign.save()
        return campaign

    def pending(self) -> list[RunRecord]:
        return [r for r in self.runs if r.state != "completed" and r.state != "refused"]


def campaign_sessions(folder: Path) -> list[Path]:
    """The sessions of a campaign folder: its completed runs' (campaign.json says where a
    live campaign's recorder put them), else every .mcap in sessions/ or the folder."""
    path = folder / CAMPAIGN_FILE
    if path.exists():
        runs = json.loads(path.read_text(encoding="utf-8"))["runs"]
        return [Path(openable_path(r["session"], folder / "sessions", local_sessions()))
                for r in runs if r["state"] == "completed" and r["session"]]
    return sorted((folder / "sessions").glob("*.mcap")) or sorted(folder.glob("*.mcap"))


# One run, recorded in the folder: the run that went to its end, or RunError.
ExecuteRun = Callable[[RunStep, Path], RunResult]


class PauseAtRunEnd:
    """Ctrl-Z (SIGTSTP) pauses the campaign once the run in progress has ended, so that no
    motion is cut short; `fg` (SIGCONT) goes on. Ctrl-C (SIGINT) is noted as well as
    raised, so that an interrupt Python had to drop (one raised in a finalizer is only
    printed) still stops the campaign when the run ends. Only where signals can be handled
    (the main thread of a process with job control)."""

    def __init__(self) -> None:
        self.requested = False
        self.interrupted = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> PauseAtRunEnd:
        if threading.current_thread() is threading.main_thread():
            if hasattr(signal, "SIGTSTP"):
                self._previous[signal.SIGTSTP] = signal.signal(signal.SIGTSTP, self._request)
            self._previous[signal.SIGINT] = signal.signal(signal.SIGINT, self._interrupt)
        return self

    def __exit__(self, *_exc: object) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)

    def _request(self, _signum: int, _frame: object) -> None:
        self.requested = True
        print("\nfixlab campaign: pausing when this run ends (Ctrl-C aborts)", file=sys.stderr,
              flush=True)

    def _interrupt(self, _signum: int, _frame: object) -> None:
        self.interrupted = True
        raise KeyboardInterrupt

    def pause_if_requested(self, done: int, total: int) -> None:
        if not self.requested:
            return
        self.requested = False
        print(f"fixlab campaign: paused after run {done} of {total}; `fg` to go on",
              file=sys.stderr, flush=True)
        os.kill(os.getpid(), signal.SIGSTOP)  # the shell's job control resumes us
        print("fixlab campaign: going on", file=sys.stderr, flush=True)


def carry_out(campaign: Campaign, execute: ExecuteRun, *, progress: bool = True) -> None:
    """Run every run not yet completed, saving the campaign after each; Ctrl-C stops
    after marking the run in progress aborted (its session is closed as such); Ctrl-Z
    pauses between runs."""
    with PauseAtRunEnd() as pause:
        _carry_out(campaign, execute, progress, pause)


def _carry_out(campaign: Campaign, execute: ExecuteRun, progress: bool,
               pause: PauseAtRunEnd) -> None:
    todo = campaign.pending()
    done_before = len(campaign.runs) - len(todo)
    started = time.monotonic()
    lab_done_s = 0.0  # estimated lab time of the runs done so far, for the ETA
    for n, run in enumerate(todo, start=1):
        if progress:
            eta = ""
            if lab_done_s > 0:
                left_s = sum(estimated_lab_s(r.step.params) for r in todo[n - 1:])
                rate = (time.monotonic() - started) / lab_done_s
                eta = f", ETA {left_s * rate / 60:.1f} min"
            print(f"[run {done_before + n} of {len(campaign.runs)}{eta}] {run.name}",
                  file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            run.end(execute(run.step, campaign.sessions_dir))
        except RunError as exc:
            run.end(exc)
        except KeyboardInterrupt:
            run.state, run.reason = "aborted", "interrupted (Ctrl-C)"
            campaign.save()
            raise
        finally:
            run.wall_s = time.monotonic() - t0
            lab_done_s += estimated_lab_s(run.step.params)
        if run.state != "completed" and progress:
            print(f"   {run.state}: {run.reason}", file=sys.stderr, flush=True)
        campaign.save()
        if pause.interrupted:  # Ctrl-C came, but not through the run: stop here
            raise KeyboardInterrupt
        pause.pause_if_requested(done_before + n, len(campaign.runs))


def write_report(campaign: Campaign) -> tuple[Path, str]:
    """Identify from the campaign's completed sessions and write report/; returns the
    report page and the printed summary (services.report renders it)."""
    from services.report import write_report as write  # jinja2 and matplotlib only here

    return write(campaign)


def virtual_executor(seed: int = 0, renderer: str = "projection",
                     config: ServiceConfig | None = None) -> tuple[ExecuteRun, Any]:
    """Runs on one VirtualLab (built once, kept across runs like the real lab; `config`'s,
    None: the lab's defaults), its fields drawn by `renderer` (sim.renderers)."""
    from services.virtual import VirtualLab

    lab = VirtualLab.started(config, seed=seed, renderer=renderer)

    def execute(step: RunStep, folder: Path) -> RunResult:
        return lab.carry_out(run_plan(step), folder=folder)

    return execute, lab


def live_executor(session: Any, keys: Any, *, wait_s: float = 60.0, progress: bool = True
                  ) -> ExecuteRun:
    """Runs against the running lab over Zenoh. A run that fails because a service died
    is marked failed; the campaign then waits up to `wait_s` for the lab to be whole."""
    from services.client import AliveWatcher
    from services.experiment import LOOP_SERVICES, run_experiment

    def attempt(step: RunStep) -> RunResult:
        # After a failed run the robot may still be braking: wait for it, a while.
        deadline = time.monotonic() + 20.0
        retried = False
        while True:
            try:
                return run_experiment(session, keys, step.params, focal_mm=step.focal_mm,
                                      progress=progress, record=True)
            except RunError as exc:
                # A world that fell behind real time once (a loaded machine) is worth one
                # more try; its failed session stays, marked so.
                timing_only = bool(exc.problems) and all(
                    p.kind == "timing" for p in exc.problems)
                if timing_only and not retried:
                    retried = True
                    print(f"{step.name}: {exc}; trying once more", file=sys.stderr)
                    continue
                if not exc.busy or time.monotonic() > deadline:
                    raise
                time.sleep(0.5)

    def execute(step: RunStep, _folder: Path) -> RunResult:
        try:
            return attempt(step)
        except RunError as exc:
            watcher = AliveWatcher(session, keys)
            try:
                missing = watcher.wait_for(LOOP_SERVICES, wait_s)
            finally:
                watcher.close()
            if missing:
                raise RuntimeError(f"{step.name} failed ({exc}) and {', '.join(sorted(missing))}"
                                   f" did not come back within {wait_s:g} s") from exc
            raise

    return execute
