"""`fixlab campaign`: carry out a plan (services.plans), one recorded session per run, in
real time against the running lab or in virtual time (services.virtual), then identify
the system from the sessions and write the report.

The campaign's folder holds `sessions/` (one MCAP per run), `campaign.json` (the plan,
each run's outcome, rewritten after every run, so an interrupted campaign resumes where it
stopped, and how each sitting was run) and `report/` (results.json, the figures,
report.html).

Virtual runs are independent: each is carried out in a fresh lab built with the campaign's
seed, so they can run in any order, in worker processes or on a Dask cluster
(services.workpool), and give the same numbers as one after the other in one process.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocol.config import ServiceConfig
from services.home import fixlab_home
from services.plans import RunStep, estimated_lab_s, run_plan
from services.run_result import RunError, RunResult
from services.sessions import openable_path, sessions_dir, summary_path
from services.workpool import Finished, InProcessPool, WorkPool, describe_execution

if TYPE_CHECKING:
    from services.virtual import Timings


def local_sessions() -> Path:
    """This machine's sessions folder (where a bind mount or `sessions --fetch` puts them)."""
    return sessions_dir(fixlab_home())


CAMPAIGN_FILE = "campaign.json"


@dataclass(frozen=True, slots=True)
class Ended:
    """How a run ended, as its task gives it back (from a worker: plain, picklable
    values). `files`: the session's files, (name, bytes), when the worker's folder is not
    this machine's; `timings`: where the run's wall time went (virtual runs)."""

    state: str
    reason: str
    session: str | None
    files: tuple[tuple[str, bytes], ...] = ()
    timings: dict[str, float] = field(default_factory=dict)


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
                "focal_mm": step.focal_mm, "law": step.law, "zoom_margin": step.zoom_margin,
                "state": self.state,
                "session": self.session, "reason": self.reason, "wall_s": self.wall_s}

    def take(self, ended: Ended, folder: Path) -> None:
        """Keep what the run's task gave back; the session's files it carried are written
        to `folder`."""
        self.state, self.reason, self.session = ended.state, ended.reason, ended.session
        if ended.files:
            folder.mkdir(parents=True, exist_ok=True)
            for name, data in ended.files:
                (folder / name).write_bytes(data)
            if self.session is not None:
                self.session = str(folder / Path(self.session).name)

    @classmethod
    def from_json(cls, saved: dict[str, Any]) -> RunRecord:
        step = RunStep(saved["name"], saved["params"], saved["focal_mm"], saved.get("law"),
                       saved.get("zoom_margin"))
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
    sittings: list[dict[str, Any]] = field(default_factory=list)  # how each was run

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
            "sittings": self.sittings, "runs": [r.to_json() for r in self.runs]}, indent=2),
            encoding="utf-8")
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
            timings, sittings = saved.get("timings", {}), saved.get("sittings", [])
        else:
            timings, sittings = {}, []
        campaign = cls(folder, plan, runs, runner, timings, sittings)
        campaign.save()
        return campaign

    def pending(self) -> list[RunRecord]:
        return [r for r in self.runs if r.state != "completed" and r.state != "refused"]

    def how_run(self) -> list[str]:
        """Each sitting's execution in a line (the report's)."""
        return [describe_execution(s) for s in self.sittings]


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
# One run as a pool's task: recorded in the folder (None: in a scratch folder, its files
# given back), and how it ended.
RunTask = Callable[[RunStep, "str | None"], Ended]


def ended_of(execute: ExecuteRun, step: RunStep, folder: str | None) -> Ended:
    """Carry out one run and say how it ended (never raising RunError: a failed or refused
    run is an outcome; Ctrl-C ends it aborted, its session closed as such). With folder
    None the session is recorded in a scratch folder and its files are given back."""
    scratch = Path(tempfile.mkdtemp(prefix="fixlab-run-")) if folder is None else None
    record = RunRecord(0, step)
    try:
        try:
            record.end(execute(step, scratch or Path(folder or ".")))
        except RunError as exc:
            record.end(exc)
        except KeyboardInterrupt:
            record.state, record.reason = "aborted", "interrupted (Ctrl-C)"
        files: tuple[tuple[str, bytes], ...] = ()
        if scratch is not None and record.session is not None:
            mcap = Path(record.session)
            files = tuple((p.name, p.read_bytes()) for p in (mcap, summary_path(mcap))
                          if p.is_file())
        return Ended(record.state, record.reason, record.session, files)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


class PauseAtRunEnd:
    """Ctrl-Z (SIGTSTP) pauses the campaign once the run in progress has ended, so that no
    motion is cut short; `fg` (SIGCONT) goes on. Ctrl-C (SIGINT) is noted as well as
    raised, so that an interrupt Python had to drop (one raised in a finalizer is only
    printed) still stops the campaign when the run ends. Only where signals can be handled
    (the main thread of a process with job control)."""

    def __init__(self) -> None:
        self.requested = False
        self.interrupted = False
        self.at_once = 1  # runs in progress side by side: what the pause waits for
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
        which = "this run ends" if self.at_once == 1 else "the runs in progress end"
        print(f"\nfixlab campaign: pausing when {which} (Ctrl-C aborts)", file=sys.stderr,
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


def carry_out(campaign: Campaign, task: RunTask, *, pool: WorkPool | None = None,
              progress: bool = True, record_in: Path | None = None,
              files_back: bool = False) -> None:
    """Run every run not yet completed, as `pool`'s tasks (default: one after the other in
    this process), saving the campaign after each. Ctrl-C stops after marking the runs in
    progress aborted (their sessions closed as such); Ctrl-Z pauses once the runs in
    progress have ended. The tasks record in `record_in` (default: the campaign's
    sessions/), or, `files_back`, in their workers' scratch folders, the files given back
    to sessions/."""
    # Absolute: a worker's working folder may not be this process's (a Dask worker's).
    folder = None if files_back else str((record_in or campaign.sessions_dir).absolute())
    with PauseAtRunEnd() as pause:
        _carry_out(campaign, task, pool or InProcessPool(), progress, pause, folder)


def _carry_out(campaign: Campaign, task: RunTask, pool: WorkPool, progress: bool,
               pause: PauseAtRunEnd, folder: str | None) -> None:
    todo = deque(campaign.pending())
    total, done = len(campaign.runs), len(campaign.runs) - len(todo)
    started_n = done
    started = time.monotonic()
    lab_done_s = 0.0  # estimated lab time of the runs done so far, for the ETA
    running: dict[str, tuple[RunRecord, float]] = {}  # by task tag: the run, its start
    campaign.sessions_dir.mkdir(parents=True, exist_ok=True)
    pause.at_once = pool.jobs

    def finish(run: RunRecord, t0: float, finished: Finished) -> None:
        nonlocal lab_done_s, done
        if finished.interrupted:
            run.state, run.reason = "aborted", f"interrupted (Ctrl-C): {finished.lost}"
        elif finished.lost:
            run.state, run.reason = "failed", finished.lost
        else:
            ended: Ended = finished.value
            run.take(ended, campaign.sessions_dir)
            campaign.add_timings(ended.timings)
        run.wall_s = time.monotonic() - t0
        lab_done_s += estimated_lab_s(run.step.params)
        done += 1
        if run.state != "completed" and progress:
            print(f"   {run.name}: {run.state}: {run.reason}" if pool.jobs > 1 else
                  f"   {run.state}: {run.reason}", file=sys.stderr, flush=True)
        campaign.save()

    try:
        while todo or running:
            while todo and len(running) < pool.jobs and not pause.requested:
                run = todo.popleft()
                started_n += 1
                if progress:
                    eta = ""
                    if lab_done_s > 0:
                        left_s = sum(estimated_lab_s(r.step.params)
                                     for r in [*todo, run, *(r for r, _ in running.values())])
                        rate = (time.monotonic() - started) / lab_done_s
                        eta = f", ETA {left_s * rate / 60:.1f} min"
                    print(f"[run {started_n} of {total}{eta}] {run.name}", file=sys.stderr,
                          flush=True)
                tag = f"run {run.index + 1} ({run.name})"
                running[tag] = (run, time.monotonic())
                pool.submit(tag, task, run.step, folder)
            if running:
                finished = pool.next_finished()
                run, t0 = running.pop(str(finished.tag))
                finish(run, t0, finished)
                if run.state == "aborted" or pause.interrupted:
                    raise KeyboardInterrupt  # Ctrl-C came, in the run or beside it
            if not running and todo:  # nothing left: no pause to ask for
                pause.pause_if_requested(done, total)
    except KeyboardInterrupt:
        for finished in pool.interrupt():
            if str(finished.tag) in running:
                run, t0 = running.pop(str(finished.tag))
                finish(run, t0, finished)
        for run, t0 in running.values():  # none came back
            run.state, run.reason, run.wall_s = ("aborted", "interrupted (Ctrl-C)",
                                                 time.monotonic() - t0)
        campaign.save()
        raise


def write_report(campaign: Campaign) -> tuple[Path, str]:
    """Identify from the campaign's completed sessions and write report/; returns the
    report page and the printed summary (services.report renders it)."""
    from services.report import write_report as write  # jinja2 and matplotlib only here

    return write(campaign)


def timing_totals(timings: Timings) -> dict[str, float]:
    """A virtual lab's Timings as campaign.json sums them."""
    return {"lab_s": timings.lab_s, "physics_s": timings.physics_s,
            "render_s": timings.render_s, "ncc_s": timings.ncc_s,
            "recording_s": timings.recording_s, "scheduling_s": timings.scheduling_s(),
            "events": float(timings.events)}


def _no_timings() -> Timings:
    from services.virtual import Timings

    return Timings()


@dataclass
class VirtualRuns:
    """Virtual runs, each in a fresh VirtualLab (`config`'s, None: the lab's defaults) with
    the world's `seed`, its fields drawn by `renderer` (sim.renderers): a run's numbers
    depend on its step and the seed only, whichever process runs it and whatever ran
    before. Picklable: a worker process or a Dask worker runs it as well as this one.
    `timings`: summed over the runs carried out by this copy."""

    seed: int = 0
    renderer: str = "projection"
    config: ServiceConfig | None = None
    timings: Timings = field(default_factory=_no_timings)
    _last: Timings | None = field(default=None, init=False, repr=False)

    def __call__(self, step: RunStep, folder: Path) -> RunResult:
        from services.virtual import VirtualLab

        lab = VirtualLab.started(self.config, seed=self.seed, renderer=self.renderer)
        try:
            return lab.carry_out(run_plan(step), folder=folder)
        finally:
            self.timings.add(lab.timings)
            self._last = lab.timings

    def ended(self, step: RunStep, folder: str | None) -> Ended:
        """The run as a pool's task (RunTask), with its lab's timings."""
        self._last = None
        ended = ended_of(self, step, folder)
        if self._last is None:
            return ended
        return dataclasses.replace(ended, timings=timing_totals(self._last))


def virtual_executor(seed: int = 0, renderer: str = "projection",
                     config: ServiceConfig | None = None) -> tuple[RunTask, VirtualRuns]:
    """Virtual runs as a campaign's task, and what sums their timings in this process."""
    runs = VirtualRuns(seed, renderer, config)
    return runs.ended, runs


def live_executor(session: Any, keys: Any, *, wait_s: float = 60.0, progress: bool = True
                  ) -> RunTask:
    """Runs against the running lab over Zenoh. A run that fails because a service died
    is marked failed; the campaign then waits up to `wait_s` for the lab to be whole."""
    from services.client import AliveWatcher
    from services.experiment import LOOP_SERVICES, carry_out

    def attempt(step: RunStep) -> RunResult:
        # After a failed run the robot may still be braking: wait for it, a while.
        deadline = time.monotonic() + 20.0
        retried = False
        while True:
            try:
                # The campaign's own step, whole (its name, law and zoom with it; the live
                # lab waits for the target in view instead of settling).
                return carry_out(session, keys, run_plan(step, settle_s=0.0),
                                 progress=progress, recording_required=True)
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

    return functools.partial(ended_of, execute)
